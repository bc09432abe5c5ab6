"""Generalizable neural feature field (GNFactor style), used only at training time.

The voxel feature volume ``v`` from the 3D UNet is read by trilinear interpolation at 3D points along
camera rays; a small ResNet-FC MLP turns (interpolated feature, encoded position, encoded view
direction) into a density, a colour and a vision-language feature, and volume rendering (paper
eqs. (1)-(2)) integrates them per ray. The rendered colour/feature are regressed onto the target views
(paper eq. (3)); the loss back-propagates into ``v`` and so into the voxel encoder.

Conventions:

- ``v_BCDHW`` is laid out as ``[B, C, X, Y, Z]`` (world x, y, z, see :mod:`nsactor.modules.voxelizer`).
  ``F.grid_sample`` takes grid coordinates in (W, H, D) order, i.e. (z, y, x) here, so the world point
  is flipped before sampling. (GNFactor passes (x, y, z) unflipped, which samples its x-first volume with
  world z along the volume's x axis; a learned field tolerates that, but it is not the geometry.)
- World points map to grid coordinates ``2 (p - min) / (max - min) - 1`` with ``align_corners=False``,
  so -1/+1 are the outer faces of the box and voxel i's centre is at ``min + (i + 0.5) * voxel_size``,
  the centre :func:`nsactor.envs.geometry.voxel_index_to_point` returns.
- Rays and cameras follow :mod:`nsactor.modules.rendering` (unit ray directions, so ``t``, ``near``/``far`` and
  ``depth_std`` are metres along the ray; OpenCV camera axes; ``pixel_offset``), where the volume rendering, the
  sampling along rays and the rays from cameras live.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from nsactor.modules.conventions import SCENE_BOUNDS

# the renderer's pure functions; the public ones are re-exported here for the imports that name this module
from nsactor.modules.rendering import (  # noqa: F401
    RenderResult,
    _rand,
    _randn,
    gather_pixels,
    pixel_rays,
    ray_box_intersection,
    sample_pdf,
    sample_rays,
    volume_render,
)
from torch import nn


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------
@dataclass
class FeatureFieldConfig:
    """Configuration of :class:`FeatureField`. Use :meth:`paper` or :meth:`cpu` for presets.

    Args:
        in_channels: channels ``C`` of the feature volume ``v`` (GNFactor ``d_latent`` 128).
        d_hidden: MLP width (GNFactor 512).
        n_blocks: ResNet-FC blocks (GNFactor 5).
        n_latent_blocks: the first this many blocks get the voxel feature added (GNFactor
            ``combine_layer`` 3); clipped to ``n_blocks``.
        num_freqs: positional-encoding frequencies (GNFactor 6), frequencies ``freq_factor * 2**k``.
        freq_factor: GNFactor 1.5.
        use_viewdirs: encode the ray direction too (colour and feature are view dependent, paper).
        d_feat: size of the 2D teacher embedding the field regresses (paper/GNFactor 512; 384 for the
            offline MiniLM semantic teacher).
        n_coarse: stratified samples per ray (GNFactor 64).
        n_importance: inverse-CDF samples from the coarse weights (GNFactor ``n_fine - n_fine_depth`` 16).
        n_depth_guided: Gaussian samples around the coarse expected depth (GNFactor ``n_fine_depth`` 16).
        depth_std: std of the depth-guided samples, metres along the ray (GNFactor 0.001).
        near: ray start, metres (GNFactor ``z_near`` 0.1).
        far: ray end, metres (GNFactor ``z_far`` 4.0).
        rays_per_step: rays sampled per training step and batch item (GNFactor ``ray_chunk_size`` 512);
            read by the caller that samples rays.
        lambda_rgb: weight of the colour MSE (GNFactor 1.0).
        lambda_feat: weight of the feature MSE (GNFactor ``lambda_embed`` 0.01).
        lambda_recon: weight of the whole reconstruction loss in the agent's total loss (GNFactor
            ``lambda_nerf`` 0.01; paper eq. (7) ``lambda_recon``). Not used inside this module.
        bounds: scene box of the volume, metres.
        clip_rays_to_bounds: intersect each ray with the box and sample only inside ``[near, far]`` and
            the box. Our addition (GNFactor samples all of [0.1, 4.0] m): with the density masked
            outside the box it renders the same thing with samples 2-4x denser where the scene is.
        mask_outside_bounds: density is exactly zero outside the box (the volume has no information
            there; the interpolated feature is zero anyway). Rays that miss the scene render black.
        density_activation: ``"relu"`` (GNFactor) or ``"softplus"`` (smooth; no dead density at init).
    """

    in_channels: int = 128
    d_hidden: int = 512
    n_blocks: int = 5
    n_latent_blocks: int = 3
    num_freqs: int = 6
    freq_factor: float = 1.5
    use_viewdirs: bool = True
    d_feat: int = 512
    n_coarse: int = 64
    n_importance: int = 16
    n_depth_guided: int = 16
    depth_std: float = 0.001
    near: float = 0.1
    far: float = 4.0
    rays_per_step: int = 512
    lambda_rgb: float = 1.0
    lambda_feat: float = 0.01
    lambda_recon: float = 0.01
    bounds: tuple[float, float, float, float, float, float] = SCENE_BOUNDS
    clip_rays_to_bounds: bool = False
    mask_outside_bounds: bool = True
    density_activation: str = "relu"

    def __post_init__(self):
        for name in ("in_channels", "d_hidden", "n_blocks", "d_feat", "n_coarse", "rays_per_step"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for name in ("n_latent_blocks", "num_freqs", "n_importance", "n_depth_guided"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near}, far={self.far}")
        if self.depth_std < 0:
            raise ValueError(f"depth_std must be >= 0 (metres), got {self.depth_std}")
        if self.density_activation not in ("relu", "softplus"):
            raise ValueError(f"density_activation must be 'relu' or 'softplus', got {self.density_activation!r}")
        if len(self.bounds) != 6 or not all(self.bounds[i] < self.bounds[i + 3] for i in range(3)):
            raise ValueError(f"bounds must be (min xyz, max xyz) with min < max, got {self.bounds!r}")
        self.bounds = tuple(float(b) for b in self.bounds)
        for name in ("lambda_rgb", "lambda_feat", "lambda_recon"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def n_fine(self) -> int:
        """Samples per ray in the fine pass (coarse + importance + depth-guided, merged)."""
        return self.n_coarse + self.n_importance + self.n_depth_guided

    @classmethod
    def paper(cls, **overrides) -> FeatureFieldConfig:
        """GNFactor's renderer settings (``conf/method/GNFACTOR_BC.yaml``) for the 128-channel volume."""
        return replace(cls(), **overrides)

    @classmethod
    def cpu(cls, **overrides) -> FeatureFieldConfig:
        """Cheap settings for CPU runs: 32-channel volume, 128 rays x (24 + 8 + 8) samples, 64-wide MLP."""
        base = cls(
            in_channels=32,
            d_hidden=64,
            n_blocks=2,
            n_latent_blocks=2,
            d_feat=384,
            n_coarse=24,
            n_importance=8,
            n_depth_guided=8,
            # Ours: 1 mm (GNFactor) is far below the ~4 cm coarse spacing here; 1 cm spreads the samples.
            depth_std=0.01,
            rays_per_step=128,
            clip_rays_to_bounds=True,
            density_activation="softplus",
        )
        return replace(base, **overrides)


# ----------------------------------------------------------------------------------------------
# Field network
# ----------------------------------------------------------------------------------------------
class PositionalEncoding(nn.Module):
    """``[x, sin(f_k x), cos(f_k x)]`` with ``f_k = freq_factor * 2**k`` (NeRF/pixelNeRF encoding)."""

    def __init__(self, d_in: int, num_freqs: int, freq_factor: float):
        super().__init__()
        self.register_buffer("freqs", freq_factor * 2.0 ** torch.arange(num_freqs), persistent=False)
        self.d_out = d_in * (1 + 2 * num_freqs)

    def forward(self, x_N: torch.Tensor) -> torch.Tensor:
        xf = (x_N.unsqueeze(-1) * self.freqs).flatten(-2)  # [..., d_in * F]
        return torch.cat([x_N, torch.sin(xf), torch.cos(xf)], dim=-1)


class _ResnetBlockFC(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.fc0 = nn.Linear(width, width)
        self.fc1 = nn.Linear(width, width)
        # pixelNeRF/DVR init: the residual branch starts at zero, so each block starts as identity.
        nn.init.kaiming_normal_(self.fc0.weight, mode="fan_in")
        nn.init.zeros_(self.fc0.bias)
        nn.init.zeros_(self.fc1.weight)
        nn.init.zeros_(self.fc1.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc1(F.relu(self.fc0(F.relu(x))))


class FieldMLP(nn.Module):
    """ResNet-FC (pixelNeRF/GNFactor ``ResnetFC``): the voxel feature is added through a linear layer
    before each of the first ``n_latent_blocks`` blocks. Output: ``1 + 3 + d_feat`` raw channels."""

    def __init__(self, d_in: int, d_latent: int, cfg: FeatureFieldConfig):
        super().__init__()
        self.lin_in = nn.Linear(d_in, cfg.d_hidden)
        self.lin_latent = nn.ModuleList(
            [nn.Linear(d_latent, cfg.d_hidden) for _ in range(min(cfg.n_latent_blocks, cfg.n_blocks))]
        )
        self.blocks = nn.ModuleList([_ResnetBlockFC(cfg.d_hidden) for _ in range(cfg.n_blocks)])
        self.lin_out = nn.Linear(cfg.d_hidden, 4 + cfg.d_feat)
        for lin in [self.lin_in, self.lin_out, *self.lin_latent]:
            nn.init.kaiming_normal_(lin.weight, mode="fan_in")
            nn.init.zeros_(lin.bias)

    def forward(self, x_NI: torch.Tensor, latent_NC: torch.Tensor) -> torch.Tensor:
        h = self.lin_in(x_NI)
        for i, block in enumerate(self.blocks):
            if i < len(self.lin_latent):
                h = h + self.lin_latent[i](latent_NC)
            h = block(h)
        return self.lin_out(F.relu(h))


# Keys of the dict returned by FeatureField.render (pass-specific suffix "_coarse" / "_fine").
RENDER_KEYS = ("rgb", "feat", "depth", "opacity", "weights", "t")


class FeatureField(nn.Module):
    """Generalizable neural feature field over a voxel feature volume (GNFactor ``NeuralRenderer``).

    Coarse and fine passes share one MLP (GNFactor ``share_mlp: True``).

    Args:
        cfg: :class:`FeatureFieldConfig`.

    Examples:
        >>> cfg = FeatureFieldConfig.cpu(d_feat=8)
        >>> field = FeatureField(cfg)
        >>> v = torch.randn(1, cfg.in_channels, 16, 16, 16)
        >>> o = torch.tensor([[[0.2, 0.0, 2.0]]]).expand(1, 4, 3)
        >>> d = torch.tensor([[[0.0, 0.0, -1.0]]]).expand(1, 4, 3)
        >>> out = field.render(v, o, d, generator=torch.Generator().manual_seed(0))
        >>> out["rgb_fine"].shape, out["feat_fine"].shape, out["depth_coarse"].shape
        (torch.Size([1, 4, 3]), torch.Size([1, 4, 8]), torch.Size([1, 4]))
    """

    def __init__(self, cfg: FeatureFieldConfig):
        super().__init__()
        self.cfg = cfg
        b = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("bounds_min", b[:3].clone(), persistent=False)
        self.register_buffer("bounds_size", (b[3:] - b[:3]).clone(), persistent=False)
        self.encode_xyz = PositionalEncoding(3, cfg.num_freqs, cfg.freq_factor)
        d_in = self.encode_xyz.d_out
        if cfg.use_viewdirs:
            self.encode_dir = PositionalEncoding(3, cfg.num_freqs, cfg.freq_factor)
            d_in += self.encode_dir.d_out
        self.mlp = FieldMLP(d_in, cfg.in_channels, cfg)

    # -- field ------------------------------------------------------------------------------------
    def world_to_grid(self, points_P3: torch.Tensor) -> torch.Tensor:
        """World metres -> normalized box coordinates in [-1, 1] per axis, (x, y, z) order."""
        return 2.0 * (points_P3 - self.bounds_min) / self.bounds_size - 1.0

    def sample_volume(self, v_BCDHW: torch.Tensor, points_BP3: torch.Tensor) -> torch.Tensor:
        """Trilinear voxel features ``[B, P, C]`` at world points; exactly zero outside the box."""
        B, P, _ = points_BP3.shape
        grid_BP3 = self.world_to_grid(points_BP3)
        # grid_sample's last grid dim indexes (W, H, D) = (z, y, x) of our [B, C, X, Y, Z] volume.
        g = grid_BP3.flip(-1).reshape(B, 1, 1, P, 3).to(v_BCDHW.dtype)
        feat_BCP = F.grid_sample(v_BCDHW, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        inside_BP1 = (grid_BP3.abs() <= 1.0).all(-1, keepdim=True)
        return feat_BCP.reshape(B, -1, P).transpose(1, 2) * inside_BP1

    def query(
        self, v_BCDHW: torch.Tensor, points_BP3: torch.Tensor, dirs_BP3: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Field values at world points: density ``[B, P]`` (>= 0), rgb ``[B, P, 3]`` in (0, 1),
        feature ``[B, P, d_feat]``."""
        latent_BPC = self.sample_volume(v_BCDHW, points_BP3)
        grid_BP3 = self.world_to_grid(points_BP3)
        enc = [self.encode_xyz(grid_BP3)]
        if self.cfg.use_viewdirs:
            enc.append(self.encode_dir(dirs_BP3))
        raw = self.mlp(torch.cat(enc, dim=-1), latent_BPC)
        sigma = F.relu(raw[..., 0]) if self.cfg.density_activation == "relu" else F.softplus(raw[..., 0])
        if self.cfg.mask_outside_bounds:
            sigma = sigma * (grid_BP3.abs() <= 1.0).all(-1)
        return sigma, torch.sigmoid(raw[..., 1:4]), raw[..., 4:]

    # -- rendering --------------------------------------------------------------------------------
    def _composite(self, v, rays_o_BR3, rays_d_BR3, t_BRS, t_far_BR) -> dict[str, torch.Tensor]:
        B, R, S = t_BRS.shape
        points = rays_o_BR3.unsqueeze(2) + t_BRS.unsqueeze(-1) * rays_d_BR3.unsqueeze(2)  # [B, R, S, 3]
        dirs = rays_d_BR3.unsqueeze(2).expand(B, R, S, 3)
        sigma, rgb, feat = self.query(v, points.reshape(B, R * S, 3), dirs.reshape(B, R * S, 3))
        # GNFactor closes the last interval at the far end of the ray (its delta_inf = far - t_last).
        far_delta = (t_far_BR.unsqueeze(-1) - t_BRS[..., -1:]).clamp(min=0)
        out = volume_render(sigma.reshape(B, R, S), rgb.reshape(B, R, S, 3), t_BRS, far_delta)
        # Same weights for the feature (eq. (2)); rendered separately to avoid concatenating big tensors.
        feat_BRF = torch.einsum("brs,brsf->brf", out.weights, feat.reshape(B, R, S, -1))
        return {
            "rgb": out.values,
            "feat": feat_BRF,
            "depth": out.depth,
            "opacity": out.weights.sum(-1),
            "weights": out.weights,
            "t": t_BRS,
        }

    def render(
        self,
        v_BCDHW: torch.Tensor,
        rays_o_BR3: torch.Tensor,
        rays_d_BR3: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Render rays through the field: coarse pass, then the fine pass on the merged samples.

        In training mode the stratified/importance/depth-guided draws are random (``generator`` makes
        them reproducible); in eval mode they are deterministic (stratum midpoints, evenly spaced
        quantiles, Gaussian quantiles).

        Args:
            v_BCDHW: feature volume ``[B, C, X, Y, Z]`` over ``cfg.bounds``.
            rays_o_BR3: ray origins, world metres.
            rays_d_BR3: ray directions (normalized here).
            generator: optional ``torch.Generator`` for the random draws.

        Returns:
            dict with ``{rgb, feat, depth, opacity, weights, t}_{coarse, fine}``: ``rgb [B, R, 3]``,
            ``feat [B, R, d_feat]``, ``depth``/``opacity [B, R]``, ``weights``/``t [B, R, S]``.
        """
        cfg = self.cfg
        if v_BCDHW.ndim != 5 or v_BCDHW.shape[1] != cfg.in_channels:
            raise ValueError(f"v must be [B, {cfg.in_channels}, D, H, W], got {tuple(v_BCDHW.shape)}")
        B = v_BCDHW.shape[0]
        if rays_o_BR3.shape != rays_d_BR3.shape or rays_o_BR3.ndim != 3 or rays_o_BR3.shape[0] != B:
            raise ValueError(
                f"rays_o and rays_d must both be [{B}, R, 3], got {tuple(rays_o_BR3.shape)} "
                f"and {tuple(rays_d_BR3.shape)}"
            )
        dev, dt = rays_o_BR3.device, rays_o_BR3.dtype
        rays_d_BR3 = F.normalize(rays_d_BR3, dim=-1)
        R = rays_o_BR3.shape[1]
        if cfg.clip_rays_to_bounds:
            t_near, t_far = ray_box_intersection(rays_o_BR3, rays_d_BR3, cfg.bounds, cfg.near, cfg.far)
        else:
            t_near = torch.full((B, R), cfg.near, device=dev, dtype=dt)
            t_far = torch.full((B, R), cfg.far, device=dev, dtype=dt)
        random = self.training

        # 1. coarse: stratified samples, one per equal stratum of [t_near, t_far]
        s = torch.linspace(0.0, 1.0, cfg.n_coarse + 1, device=dev, dtype=dt)
        edges = t_near.unsqueeze(-1) + (t_far - t_near).unsqueeze(-1) * s  # [B, R, S+1]
        if random:
            u = _rand((B, R, cfg.n_coarse), dev, generator).to(dt)
        else:
            u = torch.full((B, R, cfg.n_coarse), 0.5, device=dev, dtype=dt)
        t_coarse = edges[..., :-1] + u * (edges[..., 1:] - edges[..., :-1])
        coarse = self._composite(v_BCDHW, rays_o_BR3, rays_d_BR3, t_coarse, t_far)
        out = {f"{k}_coarse": val for k, val in coarse.items()}

        # 2. fine: coarse + importance + depth-guided samples, merged and sorted, same MLP
        samples = [t_coarse]
        if cfg.n_importance > 0:
            t_imp = sample_pdf(edges, coarse["weights"], cfg.n_importance, generator, deterministic=not random)
            samples.append(t_imp)
        if cfg.n_depth_guided > 0:
            if random:
                noise = _randn((B, R, cfg.n_depth_guided), dev, generator).to(dt)
            else:
                q = (torch.arange(cfg.n_depth_guided, device=dev, dtype=dt) + 0.5) / cfg.n_depth_guided
                noise = (math.sqrt(2.0) * torch.erfinv(2.0 * q - 1.0)).expand(B, R, -1)
            t_depth = coarse["depth"].detach().unsqueeze(-1) + cfg.depth_std * noise
            samples.append(torch.maximum(torch.minimum(t_depth, t_far.unsqueeze(-1)), t_near.unsqueeze(-1)))
        if len(samples) > 1:
            t_fine = torch.sort(torch.cat(samples, dim=-1), dim=-1).values
            fine = self._composite(v_BCDHW, rays_o_BR3, rays_d_BR3, t_fine, t_far)
        else:
            fine = coarse
        out.update({f"{k}_fine": val for k, val in fine.items()})
        return out

    def reconstruction_loss(
        self,
        render_out: dict[str, torch.Tensor],
        target_rgb_BR3: torch.Tensor,
        target_feat_BRF: torch.Tensor,
        mask_BR: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``lambda_rgb (MSE_c + MSE_f) + lambda_feat (MSE_c + MSE_f)`` (GNFactor's rendering loss).

        MSEs are means over rays and channels; ``mask_BR`` (bool or float) restricts them to some rays
        (e.g. pixels with a valid target). Scale by ``cfg.lambda_recon`` in the agent's total loss.

        Returns:
            ``(loss, parts)``; ``parts`` holds detached ``rgb_coarse``, ``rgb_fine``, ``feat_coarse``,
            ``feat_fine`` MSEs and ``psnr_fine`` (colour, for logging).
        """
        if target_rgb_BR3.shape != render_out["rgb_fine"].shape:
            raise ValueError(
                f"target_rgb must be {tuple(render_out['rgb_fine'].shape)}, got {tuple(target_rgb_BR3.shape)}"
            )
        if target_feat_BRF.shape != render_out["feat_fine"].shape:
            raise ValueError(
                f"target_feat must be {tuple(render_out['feat_fine'].shape)}, got {tuple(target_feat_BRF.shape)}"
            )
        m = torch.ones(target_rgb_BR3.shape[:-1], device=target_rgb_BR3.device) if mask_BR is None else mask_BR
        m = m.to(target_rgb_BR3.dtype).unsqueeze(-1)
        denom = m.sum().clamp(min=1.0)

        def mse(pred, target):
            return ((pred - target) ** 2 * m).sum() / (denom * target.shape[-1])

        parts = {
            "rgb_coarse": mse(render_out["rgb_coarse"], target_rgb_BR3),
            "rgb_fine": mse(render_out["rgb_fine"], target_rgb_BR3),
            "feat_coarse": mse(render_out["feat_coarse"], target_feat_BRF),
            "feat_fine": mse(render_out["feat_fine"], target_feat_BRF),
        }
        loss = self.cfg.lambda_rgb * (parts["rgb_coarse"] + parts["rgb_fine"]) + self.cfg.lambda_feat * (
            parts["feat_coarse"] + parts["feat_fine"]
        )
        parts = {k: val.detach() for k, val in parts.items()}
        parts["psnr_fine"] = -10.0 * torch.log10(parts["rgb_fine"].clamp(min=1e-10))
        return loss, parts
