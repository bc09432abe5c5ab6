"""Point cloud -> PerAct 10-channel voxel grid.

Layout: ``voxels_B10DDD[b, c, ix, iy, iz]``, i.e. the three spatial dims are world x, y, z in that
order (PerAct's ``[B, X, Y, Z, C]`` grid, permuted channels-first as PerAct's agent does). z is the
vertical axis.

Channels (the order :data:`nsactor.agents.keys.VOXELS` documents):

====== ===================================================================================
0:3    scatter-mean of the world xyz of the points in the voxel, **raw metres** (see below)
3:6    scatter-mean of the point colours, as given (float in [0, 1])
6      occupancy: 1 if at least one point fell into the voxel
7:10   normalized voxel index ``index / (D - 1)`` in [0, 1]
====== ===================================================================================

Empty voxels hold zeros in channels 0:7.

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
from nsactor.envs.geometry import SCENE_BOUNDS
from torch import nn

NUM_VOXEL_CHANNELS = 10
# Channel slices into the 10-channel grid (see the module docstring).
XYZ_CHANNELS = slice(0, 3)
RGB_CHANNELS = slice(3, 6)
OCCUPANCY_CHANNEL = 6
INDEX_CHANNELS = slice(7, 10)


@dataclass
class VoxelizerConfig:
    """Configuration of :class:`Voxelizer`.

    Args:
        grid_size: voxels per side ``D`` (PerAct/GNFactor: 100, i.e. 1 cm voxels in a 1 m cube).
        bounds: scene box ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres, world frame.
    """

    grid_size: int = 100
    bounds: tuple[float, float, float, float, float, float] = SCENE_BOUNDS

    def __post_init__(self):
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
    ) -> torch.Tensor:
        """Voxelize.

        Args:
            points_BN3: world-frame points, metres.
            colors_BN3: float colours in [0, 1] (not checked per element, for speed).
            valid_BN: optional bool mask; False points are dropped.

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

        p64 = points_BN3.to(torch.float64)
        keep_BN = torch.isfinite(p64).all(-1)
        keep_BN &= ((p64 >= self.bounds_min) & (p64 <= self.bounds_max)).all(-1)
        if valid_BN is not None:
            keep_BN &= valid_BN
        idx_BN3 = self.voxel_indices(torch.nan_to_num(points_BN3))
        voxel_BN = (idx_BN3[..., 0] * d + idx_BN3[..., 1]) * d + idx_BN3[..., 2]

        # Flat output [B, 10, D^3] plus one dummy slot at the very end for dropped points. Channel c of
        # item b at voxel v sits at (b * 10 + c) * D^3 + v.
        n_vox = d**3
        flat = torch.zeros(B * NUM_VOXEL_CHANNELS * n_vox + 1, dtype=torch.float32, device=dev)
        base_B1 = (torch.arange(B, device=dev) * NUM_VOXEL_CHANNELS * n_vox).view(B, 1)
        chan_7 = torch.arange(7, device=dev) * n_vox  # xyz, rgb, count
        target_BN7 = base_B1.unsqueeze(-1) + chan_7 + voxel_BN.unsqueeze(-1)
        target_BN7 = torch.where(keep_BN.unsqueeze(-1), target_BN7, flat.numel() - 1)
        values_BN7 = torch.cat([points_BN3.float(), colors_BN3.float(), torch.ones(B, N, 1, device=dev)], dim=-1)
        values_BN7 = torch.nan_to_num(values_BN7)  # dropped NaN points must not poison the dummy slot
        flat.index_add_(0, target_BN7.reshape(-1), values_BN7.reshape(-1))

        grid_B10V = flat[:-1].view(B, NUM_VOXEL_CHANNELS, n_vox)
        count_B1V = grid_B10V[:, OCCUPANCY_CHANNEL : OCCUPANCY_CHANNEL + 1]
        grid_B10V[:, :6] /= count_B1V.clamp(min=1.0)
        count_B1V.clamp_(max=1.0)  # counts are integers >= 0, so this is the occupancy
        grid = grid_B10V.view(B, NUM_VOXEL_CHANNELS, d, d, d)
        grid[:, INDEX_CHANNELS] = self.index_grid_3DDD
        return grid
