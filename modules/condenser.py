"""Dimension condenser (3D volume -> 2D map for the VQVAE) and its inverse, the dimension expander.

The paper condenses ``v in R^{100^3 x 128}`` to ``v_2 in R^{256^2 x 3}``, tokenizes ``v_2`` with the
multi-scale VQVAE, and after the next-scale transformer expands the decoded map back to ``v_ns`` with
"the inverse structure of the dimension condenser"; ``v + v_ns`` feeds the Q-heads. The paper gives no
layer details; this is our design.

Axis choice: the volume is ``[B, C, X, Y, Z]`` with z vertical (:mod:`nsactor.modules.voxelizer`). We
fold **z** (height) into the channels, so the map is a bird's-eye view: map rows follow world x (voxel
index ix), map columns follow world y (iy). A tabletop scene spreads horizontally; its x-y layout is the
spatial structure that VAR's coarse-to-fine scales should refine, while the short vertical extent
becomes per-pixel features. The 3D->2D fold keeps every voxel (no pooling), so the expander can in
principle put height information back.

Condenser: ``Conv3d 1x1x1 (C -> c_red)`` -> fold z: ``[B, c_red * D, D, D]`` -> ``Conv2d 3x3`` x2 at
``D x D`` -> bilinear resize to ``map_size`` -> ``Conv2d 3x3 -> out_channels`` -> ``tanh`` (the VQVAE
takes images in [-1, 1], as VAR's).

Expander (mirror): ``Conv2d 3x3 (out_channels -> hidden)`` at ``map_size`` -> area resize to ``D x D`` ->
``Conv2d 3x3`` -> ``Conv2d 1x1 -> c_red * D`` -> unfold z: ``[B, c_red, D, D, D]`` -> ``Conv3d 1x1x1
(c_red -> C)``. The last conv starts at zero (``zero_init_expander``) so ``v + v_ns == v`` at
initialization: the full model starts as the no-transformer baseline and learns to use the branch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


@dataclass
class CondenserConfig:
    """Configuration shared by :class:`DimensionCondenser` and :class:`DimensionExpander`.

    Args:
        in_channels: channels ``C`` of the volume (paper 128).
        grid_size: voxels per side ``D`` (paper 100); volumes are ``D^3``.
        map_size: side of the square 2D map (paper 256; must suit the VQVAE's patch scales).
        out_channels: channels of the map (paper 3, an "image" for the VQVAE).
        reduced_channels: per-height channels ``c_red`` before folding z into channels.
        hidden_channels: width of the 2D convs.
        norm_groups: GroupNorm groups in the 2D convs (0: no norm); must divide ``hidden_channels``.
        zero_init_expander: start the expander's output conv at zero (``v_ns = 0`` at init).
    """

    in_channels: int = 128
    grid_size: int = 100
    map_size: int = 256
    out_channels: int = 3
    reduced_channels: int = 8
    hidden_channels: int = 64
    norm_groups: int = 8
    zero_init_expander: bool = True

    def __post_init__(self):
        for name in (
            "in_channels",
            "grid_size",
            "map_size",
            "out_channels",
            "reduced_channels",
            "hidden_channels",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.norm_groups < 0 or (self.norm_groups and self.hidden_channels % self.norm_groups):
            raise ValueError(
                f"norm_groups={self.norm_groups} must be 0 or divide hidden_channels={self.hidden_channels}"
            )


def _conv2d_block(cfg: CondenserConfig, c_in: int, c_out: int) -> nn.Sequential:
    norm = nn.GroupNorm(cfg.norm_groups, c_out) if cfg.norm_groups else nn.Identity()
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), norm, nn.SiLU())


class DimensionCondenser(nn.Module):
    """``v [B, C, D, D, D] -> map [B, out_channels, map_size, map_size]`` in [-1, 1].

    Args:
        cfg: :class:`CondenserConfig`.

    Examples:
        >>> cfg = CondenserConfig(in_channels=8, grid_size=12, map_size=32)
        >>> DimensionCondenser(cfg)(torch.randn(2, 8, 12, 12, 12)).shape
        torch.Size([2, 3, 32, 32])
    """

    def __init__(self, cfg: CondenserConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden_channels
        self.reduce = nn.Sequential(nn.Conv3d(cfg.in_channels, cfg.reduced_channels, 1), nn.SiLU())
        self.convs = nn.Sequential(
            _conv2d_block(cfg, cfg.reduced_channels * cfg.grid_size, h), _conv2d_block(cfg, h, h)
        )
        self.out = nn.Conv2d(h, cfg.out_channels, 3, padding=1)

    def forward(self, v_BCDHW: torch.Tensor) -> torch.Tensor:
        c, d = self.cfg.in_channels, self.cfg.grid_size
        if v_BCDHW.ndim != 5 or v_BCDHW.shape[1:] != (c, d, d, d):
            raise ValueError(f"expected v of shape [B, {c}, {d}, {d}, {d}], got {tuple(v_BCDHW.shape)}")
        x = rearrange(self.reduce(v_BCDHW), "b c x y z -> b (c z) x y")  # fold height into channels
        x = self.convs(x)
        if self.cfg.map_size != d:
            x = F.interpolate(x, size=(self.cfg.map_size,) * 2, mode="bilinear", align_corners=False)
        return torch.tanh(self.out(x))


class DimensionExpander(nn.Module):
    """``map [B, out_channels, map_size, map_size] -> v_ns [B, C, D, D, D]`` (condenser's mirror).

    Args:
        cfg: :class:`CondenserConfig` (the same one as the condenser's).
    """

    def __init__(self, cfg: CondenserConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden_channels
        self.inp = _conv2d_block(cfg, cfg.out_channels, h)
        self.convs = _conv2d_block(cfg, h, h)
        self.to_height = nn.Sequential(nn.Conv2d(h, cfg.reduced_channels * cfg.grid_size, 1), nn.SiLU())
        self.expand = nn.Conv3d(cfg.reduced_channels, cfg.in_channels, 1)
        if cfg.zero_init_expander:
            nn.init.zeros_(self.expand.weight)
            nn.init.zeros_(self.expand.bias)

    def forward(self, map_BCHW: torch.Tensor) -> torch.Tensor:
        m, d = self.cfg.map_size, self.cfg.grid_size
        if map_BCHW.ndim != 4 or map_BCHW.shape[1:] != (self.cfg.out_channels, m, m):
            raise ValueError(
                f"expected a map of shape [B, {self.cfg.out_channels}, {m}, {m}], got {tuple(map_BCHW.shape)}"
            )
        x = self.inp(map_BCHW)
        if m != d:
            if m > d:
                x = F.interpolate(x, size=(d, d), mode="area")
            else:
                x = F.interpolate(x, size=(d, d), mode="bilinear", align_corners=False)
        x = self.to_height(self.convs(x))
        x = rearrange(x, "b (c z) x y -> b c x y z", z=d)  # unfold height from channels
        return self.expand(x)


def birds_eye_view(voxels_B10DDD: torch.Tensor, map_size: int, features: str = "peract") -> torch.Tensor:
    """Parameter-free condensation: the colour of the topmost occupied voxel of every (x, y) column.

    ``[B, 10, X, Y, Z]`` PerAct voxel features -> ``[B, 3, map_size, map_size]`` in [-1, 1] (empty columns -1),
    rows along world x and columns along world y as :class:`DimensionCondenser`'s maps. NSactor's tokenizer is
    pretrained on these maps, and the learned condenser adds a residual to them, so the frozen tokenizer sees
    familiar maps from the first training step. ``features`` names the voxel layout (colours in [0, 1] for
    ``"peract"``, in [-1, 1] for ``"local"``; see :mod:`nsactor.modules.voxelizer`).
    """
    from .voxelizer import OCCUPANCY_CHANNEL, RGB_CHANNELS

    if voxels_B10DDD.ndim != 5:
        raise ValueError(f"expected voxels [B, C, X, Y, Z], got shape {tuple(voxels_B10DDD.shape)}")
    occ = voxels_B10DDD[:, OCCUPANCY_CHANNEL] > 0  # [B, X, Y, Z]
    Z = occ.shape[-1]
    heights = torch.arange(1, Z + 1, device=occ.device).view(1, 1, 1, Z)
    top = (occ * heights).amax(-1)  # 0 where the column is empty, else 1 + index of the topmost voxel
    rgb = voxels_B10DDD[:, RGB_CHANNELS]  # [B, 3, X, Y, Z]
    idx = (top - 1).clamp(min=0)[:, None, :, :, None].expand(-1, 3, -1, -1, 1)
    colour = rgb.gather(-1, idx).squeeze(-1)  # [B, 3, X, Y]
    colour = colour * 2.0 - 1.0 if features == "peract" else colour
    bev = torch.where((top > 0)[:, None], colour, torch.full_like(colour, -1.0))
    if bev.shape[-1] < map_size:  # each column's colour repeated over its cells
        bev = F.interpolate(bev, size=(map_size, map_size), mode="nearest")
    elif bev.shape[-1] > map_size:  # a map coarser than the grid averages its columns (nearest would drop them)
        bev = F.interpolate(bev, size=(map_size, map_size), mode="area")
    return bev
