"""Point cloud -> PerAct 10-channel voxel grid.

Layout: ``voxels_B10DDD[b, c, ix, iy, iz]``, i.e. the three spatial dims are world x, y, z in that
order (PerAct's ``[B, X, Y, Z, C]`` grid, permuted channels-first as PerAct's agent does). z is the
vertical axis.

Two channel layouts (``VoxelizerConfig.features``), both 10 channels:

``"peract"`` (the ``paper`` preset; the order :data:`nsactor.agents.keys.VOXELS` documents):

====== ===================================================================================
0:3    scatter-mean of the world xyz of the points in the voxel, **raw metres** (see below)
3:6    scatter-mean of the point colours, as given (float in [0, 1])
6      occupancy: 1 if at least one point fell into the voxel
7:10   normalized voxel index ``index / (D - 1)`` in [0, 1]
====== ===================================================================================

Empty voxels hold zeros in channels 0:7.

``"local"`` (the ``cpu`` preset's coarse-to-fine levels): channels 0:3 hold the mean position of the points *inside
their voxel* (``2 * (mean - centre) / voxel_size`` in [-1, 1]), 3:6 the mean colour mapped to [-1, 1] (PerAct's
``_norm_rgb``), 6 the occupancy and 7:10 the voxel index mapped to [-1, 1]. Nothing in it depends on where the box is
in the world, so a crop around any point of the scene looks the same to the encoder wherever it is (measured: the
absolute-position channels let a conv net key on where instead of what, ``learning-notes.md`` section 4), while the
in-voxel offsets keep the sub-voxel geometry.

**Colour pooling** (``VoxelizerConfig.colour``). PerAct's scatter-mean (``"mean"``, both presets' default) averages a
small coloured part into the grey of what surrounds it: in ``turn_tap``'s 6.25 cm coarse voxels the red (left) and
blue (right) handle caps, 1.6 cm wide, leave both handle voxels the same grey ((0.65, 0.67, 0.70) and (0.62, 0.64,
0.67) in [0, 1] on held-out scene 1000, measured), so the level that picks the handle cannot see which is which.
``"saturation"`` weights each point's colour by its saturation ``max(rgb) - min(rgb)`` plus a floor (0.05: a grey
point's weight), so a few coloured points tint their voxel (a cap point weighs ~0.8, a chrome one ~0.1) while a voxel
of one colour, coloured or grey, reads exactly as under the mean.

**Boxes.** ``forward(..., boxes_B6=...)`` voxelizes each batch item in its own axis-aligned box ``(min xyz, max
xyz)``: the fine level of the coarse-to-fine cascade re-voxelizes the point cloud in a small cube around the coarse
level's choice (C2F-ARM).

Why raw metres: PerAct's ``VoxelGrid.coords_to_bounding_voxel_grid`` scatter-means the raw point
coordinates (no normalization; ``voxel/voxel_grid.py``), and GNFactor keeps it. The normalized index
channels already carry a bounds-normalized position, so the raw channel adds the sub-voxel position
at an O(1) scale (the bounds are within 1.6 m of the origin).

Differences from PerAct, on purpose:

- PerAct's channel order is (xyz, rgb, **index, occupancy**) and its index channel is ``index / D``;
  this project fixed (xyz, rgb, occupancy, index) and ``index / (D - 1)`` in ``agents/keys.py``. Our own
  encoder consumes it, so nothing downstream depends on PerAct's order.
- PerAct feeds rgb normalized to [-1, 1] (``_norm_rgb``); we keep the caller's [0, 1] colours.
- A point exactly on the upper bound is kept in voxel ``D - 1`` (PerAct drops it with its cropped
  border voxels). This matches :func:`nsactor.envs.geometry.point_to_voxel_index`, which clips.

The voxel index is ``floor((p - bounds_min) / (voxel_size + 1e-12))``, computed in float64 exactly as
:func:`nsactor.envs.geometry.point_to_voxel_index` does, so action labels and voxels agree bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from nsactor.modules.conventions import SCENE_BOUNDS
from torch import nn

NUM_VOXEL_CHANNELS = 10
# Channel slices into the 10-channel grid (see the module docstring).
XYZ_CHANNELS = slice(0, 3)
RGB_CHANNELS = slice(3, 6)
OCCUPANCY_CHANNEL = 6
INDEX_CHANNELS = slice(7, 10)
VOXEL_FEATURES = ("peract", "local")
VOXEL_COLOURS = ("mean", "saturation")


@dataclass
class VoxelizerConfig:
    """Configuration of :class:`Voxelizer`.

    Args:
        grid_size: voxels per side ``D`` (PerAct/GNFactor: 100, i.e. 1 cm voxels in a 1 m cube).
        bounds: scene box ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres, world frame (the default box
            when ``forward`` is not given per-item boxes).
        features: channel layout, ``"peract"`` or ``"local"`` (module docstring).
        colour: how a voxel's colour channels pool its points: ``"mean"`` (PerAct's scatter-mean) or
            ``"saturation"`` (a mean weighted by each point's saturation ``max(rgb) - min(rgb)`` plus
            ``saturation_floor``, module docstring). A voxel of one colour reads the same either way.
        saturation_floor: the weight of a grey point (saturation 0) under ``colour="saturation"``, > 0.
    """

    grid_size: int = 100
    bounds: tuple[float, float, float, float, float, float] = SCENE_BOUNDS
    features: str = "peract"
    colour: str = "mean"
    saturation_floor: float = 0.05

    def __post_init__(self):
        if self.features not in VOXEL_FEATURES:
            raise ValueError(f"features must be one of {VOXEL_FEATURES}, got {self.features!r}")
        if self.colour not in VOXEL_COLOURS:
            raise ValueError(f"colour must be one of {VOXEL_COLOURS}, got {self.colour!r}")
        if not self.saturation_floor > 0:
            raise ValueError(f"saturation_floor must be > 0, got {self.saturation_floor!r}")
        if not isinstance(self.grid_size, int) or self.grid_size < 2:
            raise ValueError(f"grid_size must be an int >= 2, got {self.grid_size!r}")
        if len(self.bounds) != 6:
            raise ValueError(f"bounds must have 6 numbers (min xyz, max xyz), got {self.bounds!r}")
        self.bounds = tuple(float(b) for b in self.bounds)
        if not all(self.bounds[i] < self.bounds[i + 3] for i in range(3)):
            raise ValueError(f"bounds must satisfy min < max on every axis, got {self.bounds!r}")


class Voxelizer(nn.Module):
    """Scatter a batch of coloured point clouds into PerAct's 10-channel voxel grid.

    Fully vectorized: one ``index_add_`` over all points, channels and batch items; dropped points
    (outside the bounds, invalid, or non-finite) go to a dummy slot, so there is no data-dependent
    shape and no host sync.

    Args:
        cfg: :class:`VoxelizerConfig`.

    Examples:
        >>> vox = Voxelizer(VoxelizerConfig(grid_size=8))
        >>> pts = torch.tensor([[[0.2, 0.0, 1.1]]])
        >>> out = vox(pts, torch.ones(1, 1, 3))
        >>> out.shape, int(out[:, 6].sum())
        (torch.Size([1, 10, 8, 8, 8]), 1)
    """

    def __init__(self, cfg: VoxelizerConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.grid_size
        bounds = torch.tensor(cfg.bounds, dtype=torch.float64)
        self.register_buffer("bounds_min", bounds[:3].clone(), persistent=False)
        self.register_buffer("bounds_max", bounds[3:].clone(), persistent=False)
        # Same arithmetic as geometry.point_to_voxel_index: res + 1e-12 in float64.
        self.register_buffer("index_denominator", (bounds[3:] - bounds[:3]) / d + 1e-12, persistent=False)
        ar = torch.arange(d, dtype=torch.float32) / (d - 1)
        index_grid = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), dim=0)  # [3, D, D, D]
        self.register_buffer("index_grid_3DDD", index_grid, persistent=False)

    def voxel_indices(self, points_BN3: torch.Tensor) -> torch.Tensor:
        """int64 voxel indices ``[B, N, 3]`` (floor, clipped to ``[0, D-1]``), PerAct convention."""
        p = points_BN3.to(torch.float64)
        idx = torch.floor((p - self.bounds_min) / self.index_denominator).long()
        return idx.clamp_(0, self.cfg.grid_size - 1)

    def forward(
        self,
        points_BN3: torch.Tensor,
        colors_BN3: torch.Tensor,
        valid_BN: torch.Tensor | None = None,
        boxes_B6: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Voxelize.

        Args:
            points_BN3: world-frame points, metres.
            colors_BN3: float colours in [0, 1] (not checked per element, for speed).
            valid_BN: optional bool mask; False points are dropped.
            boxes_B6: optional per-item boxes ``(min xyz, max xyz)``; default: ``cfg.bounds`` for every item.

        Returns:
            float32 ``[B, 10, D, D, D]`` voxel grid (layout in the module docstring).
        """
        if points_BN3.ndim != 3 or points_BN3.shape[-1] != 3:
            raise ValueError(f"points must be [B, N, 3], got shape {tuple(points_BN3.shape)}")
        if colors_BN3.shape != points_BN3.shape:
            raise ValueError(
                f"colors must match points' shape {tuple(points_BN3.shape)}, got {tuple(colors_BN3.shape)}"
            )
        if not points_BN3.is_floating_point() or not colors_BN3.is_floating_point():
            raise TypeError(f"points and colors must be floating point, got {points_BN3.dtype} and {colors_BN3.dtype}")
        B, N, _ = points_BN3.shape
        if valid_BN is not None:
            if valid_BN.shape != (B, N) or valid_BN.dtype != torch.bool:
                raise ValueError(
                    f"valid must be a bool tensor of shape {(B, N)}, got {valid_BN.dtype} {tuple(valid_BN.shape)}"
                )
        d = self.cfg.grid_size
        dev = points_BN3.device
        # "peract": float64, the arithmetic of geometry.point_to_voxel_index, so labels and voxels agree bit for bit.
        # "local": float32 (2x cheaper), the arithmetic of the agent's own labels of box-relative voxels.
        dtype = torch.float64 if self.cfg.features == "peract" else torch.float32
        if boxes_B6 is None:
            lo_B13 = self.bounds_min.to(dtype).view(1, 1, 3)
            hi_B13 = self.bounds_max.to(dtype).view(1, 1, 3)
            denom_B13 = self.index_denominator.to(dtype).view(1, 1, 3)
        else:
            if boxes_B6.shape != (B, 6):
                raise ValueError(f"boxes must be [{B}, 6] (min xyz, max xyz), got {tuple(boxes_B6.shape)}")
            boxes = boxes_B6.to(device=dev, dtype=dtype)
            lo_B13, hi_B13 = boxes[:, None, :3], boxes[:, None, 3:]
            if not bool((hi_B13 > lo_B13).all()):
                raise ValueError("every box must satisfy min < max on every axis")
            denom_B13 = (hi_B13 - lo_B13) / d + 1e-12

        p = points_BN3.to(dtype)
        keep_BN = torch.isfinite(p).all(-1)
        keep_BN &= ((p >= lo_B13) & (p <= hi_B13)).all(-1)
        if valid_BN is not None:
            keep_BN &= valid_BN
        # Work on the kept points only (a fine cube keeps ~10% of the cloud): one gather, then every op is smaller.
        b_M, n_M = keep_BN.nonzero(as_tuple=True)
        lo_M3 = lo_B13[:, 0].expand(B, 3)[b_M]
        denom_M3 = denom_B13[:, 0].expand(B, 3)[b_M]
        rel_M3 = (p[b_M, n_M] - lo_M3) / denom_M3
        idx_M3 = torch.floor(rel_M3).clamp_(0, d - 1)
        rgb_M3 = colors_BN3[b_M, n_M].float()
        if self.cfg.features == "local":
            # position inside the voxel, [-1, 1]; colours [-1, 1]
            pos_M3 = ((rel_M3 - idx_M3) * 2.0 - 1.0).float()
            col_M3 = rgb_M3 * 2.0 - 1.0
        else:
            pos_M3, col_M3 = points_BN3[b_M, n_M].float(), rgb_M3
        idx_M3 = idx_M3.long()
        n_vox = d**3
        target_M = b_M * n_vox + (idx_M3[:, 0] * d + idx_M3[:, 1]) * d + idx_M3[:, 2]

        # One row of 7 sums (xyz, rgb, count) per voxel of every item: the result is already channels-last.
        # (a flat index_add_ with one index per value: 2.7x faster than adding 7-wide rows, measured)
        # colour="saturation" sums weighted colours and adds an eighth sum, the colour weights.
        ones_M1 = torch.ones(len(b_M), 1, device=dev)
        weighted = self.cfg.colour == "saturation"
        if weighted:
            lo_M, hi_M = torch.aminmax(rgb_M3, dim=-1)
            w_M1 = (hi_M - lo_M).unsqueeze(-1) + self.cfg.saturation_floor
            values_MW = torch.cat([pos_M3, col_M3 * w_M1, ones_M1, w_M1], dim=-1)
        else:
            values_MW = torch.cat([pos_M3, col_M3, ones_M1], dim=-1)
        width = values_MW.shape[-1]
        rows = torch.zeros(B * n_vox * width, dtype=torch.float32, device=dev)
        target_MW = target_M.unsqueeze(-1) * width + torch.arange(width, device=dev)
        rows.index_add_(0, target_MW.reshape(-1), values_MW.reshape(-1))

        sums_BVW = rows.view(B, n_vox, width)
        count_BV1 = sums_BVW[..., 6:7]
        out = torch.empty(B, n_vox, NUM_VOXEL_CHANNELS, dtype=torch.float32, device=dev)
        if weighted:  # an empty voxel has weight sum 0 and colour 0, as under "mean"
            weight_BV1 = sums_BVW[..., 7:8]
            out[..., :3] = sums_BVW[..., :3] / count_BV1.clamp(min=1.0)
            out[..., 3:6] = sums_BVW[..., 3:6] / torch.where(weight_BV1 > 0, weight_BV1, 1.0)
        else:
            out[..., :6] = sums_BVW[..., :6] / count_BV1.clamp(min=1.0)
        out[..., 6:7] = count_BV1.clamp(max=1.0)  # counts are integers >= 0, so this is the occupancy
        index = self.index_grid_3DDD * 2.0 - 1.0 if self.cfg.features == "local" else self.index_grid_3DDD
        out[..., 7:10] = index.reshape(3, n_vox).T
        # [B, D, D, D, 10] in memory, [B, 10, D, D, D] logically: channels_last_3d, what the encoders run in
        return out.view(B, d, d, d, NUM_VOXEL_CHANNELS).permute(0, 4, 1, 2, 3)
