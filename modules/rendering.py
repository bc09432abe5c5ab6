"""Volume rendering of a feature field: ray sampling from cameras, sampling along rays and compositing.

The pure functions :class:`~nsactor.modules.feature_field.FeatureField` renders with (paper eqs. (1)-(2)):
:func:`volume_render` (NeRF's quadrature), :func:`sample_pdf` (hierarchical inverse-CDF sampling),
:func:`ray_box_intersection`, and the training rays and their targets (:func:`pixel_rays`, :func:`sample_rays`,
:func:`gather_pixels`). Randomness always comes in as an optional ``torch.Generator``.

Conventions:

- Ray directions are unit vectors, so the ray parameter ``t``, ``near``/``far`` and ``depth_std`` are
  metres along the ray (pixelNeRF/GNFactor normalize their ray directions the same way: GNFactor's
  ``depth_std`` 0.001 is 1 mm, ``z_near``/``z_far`` 0.1/4.0 are metres). The rendered "depth" is the
  expected ray distance, not the z-depth of the camera frame.
- Cameras: intrinsics 3x3 in pixels, extrinsics 4x4 camera-to-world in OpenCV axes (x right, y down,
  z forward), as :mod:`nsactor.envs.keys` defines. Pixel ``(y, x)`` is at image coordinates
  ``(x + pixel_offset, y + pixel_offset)``. The default 0.5 matches our renderer
  (:func:`nsactor.envs.sim.rendering.camera_intrinsics` puts the principal point at ``W/2, H/2`` and
  :func:`nsactor.envs.sim.rendering.depth_to_points` back-projects pixel centres at ``index + 0.5``); use 0
  for OpenCV-style intrinsics with integer pixel centres.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["RenderResult", "gather_pixels", "pixel_rays", "ray_box_intersection", "sample_pdf", "sample_rays",
           "volume_render"]


# ----------------------------------------------------------------------------------------------
# Randomness helpers (randomness always comes in as an optional torch.Generator)
# ----------------------------------------------------------------------------------------------
def _rand(shape, device, generator: torch.Generator | None) -> torch.Tensor:
    if generator is None:
        return torch.rand(shape, device=device)
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def _randn(shape, device, generator: torch.Generator | None) -> torch.Tensor:
    if generator is None:
        return torch.randn(shape, device=device)
    return torch.randn(shape, generator=generator, device=generator.device).to(device)


def _randint(high: int, shape, device, generator: torch.Generator | None) -> torch.Tensor:
    if generator is None:
        return torch.randint(0, high, shape, device=device)
    return torch.randint(0, high, shape, generator=generator, device=generator.device).to(device)


# ----------------------------------------------------------------------------------------------
# Pure functions: volume rendering and sampling
# ----------------------------------------------------------------------------------------------
class RenderResult(NamedTuple):
    """Output of :func:`volume_render` (leading dims ``...`` = ``B, R``)."""

    values: torch.Tensor  # [..., C]  sum_i w_i c_i
    depth: torch.Tensor  # [...]     sum_i w_i t_i (expected ray distance, not normalized by opacity)
    weights: torch.Tensor  # [..., S]  w_i = T_i * alpha_i
    transmittance: torch.Tensor  # [..., S]  T_i = exp(-sum_{j<i} sigma_j delta_j)


def volume_render(
    sigma_BRS: torch.Tensor,
    values_BRSC: torch.Tensor,
    t_BRS: torch.Tensor,
    far_delta: float | torch.Tensor = 1e10,
) -> RenderResult:
    """Numerical quadrature of the volume-rendering integral (paper eqs. (1)-(2), NeRF's estimator).

    With ``delta_i = t_{i+1} - t_i`` (and ``far_delta`` for the last sample): ``alpha_i = 1 -
    exp(-sigma_i delta_i)``, ``T_i = prod_{j<i} (1 - alpha_j)`` (computed as ``exp(-cumsum)``, which is the
    same product without the cumprod's zero-gradient trouble), ``w_i = T_i alpha_i``.

    Args:
        sigma_BRS: non-negative densities (negative values are clamped to 0), per metre.
        values_BRSC: per-sample values (colour, feature, ...).
        t_BRS: sorted sample distances along the ray.
        far_delta: length of the last interval; NeRF uses 1e10 (an opaque background, weights sum to 1),
            GNFactor uses ``far - t_last``. A float or a tensor broadcastable to ``[..., 1]``. Do not pass
            ``inf`` (``0 * inf`` is NaN where the density is 0).

    Returns:
        :class:`RenderResult`.
    """
    if sigma_BRS.shape != t_BRS.shape:
        raise ValueError(f"sigma and t must have the same shape, got {tuple(sigma_BRS.shape)} and {tuple(t_BRS.shape)}")
    if values_BRSC.shape[:-1] != sigma_BRS.shape:
        raise ValueError(
            f"values must be sigma's shape + [C], got {tuple(values_BRSC.shape)} for sigma {tuple(sigma_BRS.shape)}"
        )
    deltas = t_BRS[..., 1:] - t_BRS[..., :-1]
    last = torch.as_tensor(far_delta, dtype=t_BRS.dtype, device=t_BRS.device)
    last = last.expand(*t_BRS.shape[:-1], 1)
    deltas = torch.cat([deltas, last], dim=-1)
    optical_depth = sigma_BRS.clamp(min=0) * deltas  # sigma_i * delta_i
    alpha = 1.0 - torch.exp(-optical_depth)
    accumulated = torch.cumsum(optical_depth, dim=-1)
    transmittance = torch.exp(-torch.cat([torch.zeros_like(accumulated[..., :1]), accumulated[..., :-1]], -1))
    weights = alpha * transmittance
    values = torch.einsum("...s,...sc->...c", weights, values_BRSC)  # a matmul: no [.., S, C] product
    depth = torch.sum(weights * t_BRS, dim=-1)
    return RenderResult(values, depth, weights, transmittance)


def sample_pdf(
    edges_BRS1: torch.Tensor,
    weights_BRS: torch.Tensor,
    n_samples: int,
    generator: torch.Generator | None = None,
    deterministic: bool = False,
) -> torch.Tensor:
    """Inverse-CDF sampling of a piecewise-constant pdf (NeRF's hierarchical sampling).

    Interval ``i`` spans ``[edges[i], edges[i+1]]`` and has probability proportional to
    ``weights[i] + 1e-5`` (the 1e-5 keeps empty rays sampling uniformly, as GNFactor does).

    Args:
        edges_BRS1: ``[..., S + 1]`` sorted interval edges.
        weights_BRS: ``[..., S]`` non-negative weights (treated as constants: detach before calling
            if they carry gradients you do not want here).
        n_samples: samples per ray.
        generator: optional generator for the uniform draws.
        deterministic: use evenly spaced quantiles ``(k + 0.5) / n`` instead of random draws.

    Returns:
        ``[..., n_samples]`` samples, sorted.
    """
    if edges_BRS1.shape[:-1] != weights_BRS.shape[:-1] or edges_BRS1.shape[-1] != weights_BRS.shape[-1] + 1:
        raise ValueError(
            f"edges must be [..., S+1] for weights [..., S], got {tuple(edges_BRS1.shape)} "
            f"and {tuple(weights_BRS.shape)}"
        )
    lead = weights_BRS.shape[:-1]
    s = weights_BRS.shape[-1]
    w = weights_BRS.detach().reshape(-1, s).clamp(min=0) + 1e-5
    edges = edges_BRS1.detach().reshape(-1, s + 1)
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf[:, :-1], torch.ones_like(cdf[:, :1])], -1)  # [N, S+1]
    n = cdf.shape[0]
    if deterministic:
        u = ((torch.arange(n_samples, device=w.device, dtype=w.dtype) + 0.5) / n_samples).expand(n, n_samples)
    else:
        u = _rand((n, n_samples), w.device, generator).to(w.dtype)
    u = u.contiguous()
    above = torch.searchsorted(cdf, u, right=True).clamp(1, s)
    below = above - 1
    cdf_lo, cdf_hi = cdf.gather(1, below), cdf.gather(1, above)
    e_lo, e_hi = edges.gather(1, below), edges.gather(1, above)
    span = cdf_hi - cdf_lo
    frac = ((u - cdf_lo) / torch.where(span < 1e-12, torch.ones_like(span), span)).clamp(0, 1)
    samples = e_lo + frac * (e_hi - e_lo)
    return torch.sort(samples, dim=-1).values.reshape(*lead, n_samples)


def ray_box_intersection(
    rays_o_BR3: torch.Tensor, rays_d_BR3: torch.Tensor, bounds, near: float, far: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-ray ``[t_near, t_far]``: the part of ``[near, far]`` inside the axis-aligned box (slab test).

    Rays that miss the box get ``t_far == t_near`` (an empty segment: zero weights).
    """
    b = torch.as_tensor(bounds, dtype=rays_o_BR3.dtype, device=rays_o_BR3.device)
    d = rays_d_BR3
    d = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12) * torch.where(d < 0, -1.0, 1.0), d)
    t0 = (b[:3] - rays_o_BR3) / d
    t1 = (b[3:] - rays_o_BR3) / d
    t_enter = torch.minimum(t0, t1).amax(-1).clamp(min=near)
    t_exit = torch.maximum(t0, t1).amin(-1).clamp(max=far)
    t_exit = torch.maximum(t_exit, t_enter)
    return t_enter, t_exit


# ----------------------------------------------------------------------------------------------
# Rays from cameras
# ----------------------------------------------------------------------------------------------
def pixel_rays(
    intrinsics_N33: torch.Tensor,
    extrinsics_N44: torch.Tensor,
    pixel_yx_N2: torch.Tensor,
    pixel_offset: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame rays through pixels: ``origins_N3``, unit ``dirs_N3`` (one camera per row).

    Args:
        intrinsics_N33: pinhole matrices in pixels.
        extrinsics_N44: camera-to-world, OpenCV axes (x right, y down, z forward).
        pixel_yx_N2: integer (row, column) pixel indices.
        pixel_offset: image coordinate of a pixel's centre relative to its index (module docstring).
    """
    uv1 = torch.stack(
        [
            pixel_yx_N2[..., 1].to(intrinsics_N33.dtype) + pixel_offset,
            pixel_yx_N2[..., 0].to(intrinsics_N33.dtype) + pixel_offset,
            torch.ones(pixel_yx_N2.shape[:-1], dtype=intrinsics_N33.dtype, device=intrinsics_N33.device),
        ],
        dim=-1,
    )
    d_cam = torch.linalg.solve(intrinsics_N33, uv1.unsqueeze(-1))  # K^-1 [u, v, 1]
    d_world = (extrinsics_N44[..., :3, :3] @ d_cam).squeeze(-1)
    return extrinsics_N44[..., :3, 3], F.normalize(d_world, dim=-1)


def sample_rays(
    intrinsics_V33: torch.Tensor,
    extrinsics_V44: torch.Tensor,
    height: int,
    width: int,
    num_rays: int,
    generator: torch.Generator | None = None,
    pixel_offset: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sample random training rays uniformly over the views and pixels.

    GNFactor draws its 512 rays from one random view per step; we draw a view per ray, which covers
    more views per step at the same cost. Accepts an optional leading batch dim (``[B, V, 3, 3]``),
    in which case every output gets a leading ``B``.

    Returns:
        ``origins_R3``, unit ``dirs_R3``, ``view_idx_R`` (int64), ``pixel_yx_R2`` (int64 row, column).
    """
    batched = intrinsics_V33.ndim == 4
    K = intrinsics_V33 if batched else intrinsics_V33.unsqueeze(0)
    E = extrinsics_V44 if batched else extrinsics_V44.unsqueeze(0)
    if K.shape[-2:] != (3, 3) or E.shape[-2:] != (4, 4) or K.shape[:2] != E.shape[:2]:
        raise ValueError(
            f"intrinsics must be [(B,) V, 3, 3] and extrinsics [(B,) V, 4, 4] with the same leading dims, "
            f"got {tuple(intrinsics_V33.shape)} and {tuple(extrinsics_V44.shape)}"
        )
    if height < 1 or width < 1 or num_rays < 1:
        raise ValueError(f"height, width and num_rays must be >= 1, got {height}, {width}, {num_rays}")
    B, V = K.shape[:2]
    dev = K.device
    view_BR = _randint(V, (B, num_rays), dev, generator)
    y_BR = _randint(height, (B, num_rays), dev, generator)
    x_BR = _randint(width, (B, num_rays), dev, generator)
    b_BR = torch.arange(B, device=dev).unsqueeze(1).expand(B, num_rays)
    pixel_yx_BR2 = torch.stack([y_BR, x_BR], dim=-1)
    origins, dirs = pixel_rays(K[b_BR, view_BR], E[b_BR, view_BR], pixel_yx_BR2, pixel_offset)
    if not batched:
        return origins[0], dirs[0], view_BR[0], pixel_yx_BR2[0]
    return origins, dirs, view_BR, pixel_yx_BR2


def gather_pixels(images_VHW_: torch.Tensor, view_idx_R: torch.Tensor, pixel_yx_R2: torch.Tensor) -> torch.Tensor:
    """Targets at sampled pixels: ``images[view, y, x]`` for ``[V, H, W, ...]`` (rgb, features, depth).

    With a leading batch dim (``images [B, V, H, W, ...]``, ``view_idx [B, R]``) it returns ``[B, R, ...]``.
    """
    if view_idx_R.ndim == 2:
        b = torch.arange(view_idx_R.shape[0], device=view_idx_R.device).unsqueeze(1)
        return images_VHW_[b, view_idx_R, pixel_yx_R2[..., 0], pixel_yx_R2[..., 1]]
    return images_VHW_[view_idx_R, pixel_yx_R2[..., 0], pixel_yx_R2[..., 1]]
