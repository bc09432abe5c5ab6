"""Action heads: feature volumes of the translation levels -> PerAct's four Q-functions (paper eq. (5)).

- Translation, one head per level (the single ``D^3`` grid of the ``paper`` preset; the coarse and the fine grid of
  the ``cpu`` preset's coarse-to-fine cascade): a 1x1x1 channel mix, then a 3x3x3 conv to one Q value per voxel
  (PerAct's ``trans_decoder`` is a 3x3x3 conv to 1 channel; mixing first keeps that conv at one output channel:
  at C=128, D=100, ~10 GMAC instead of ~221 GMAC for a 3x3x3 conv 128 -> 64, measured).
- Rotation (3 x 72 Euler bins), gripper open (2), collision (2): a 2-layer MLP on pooled features, a projection of
  the language embedding and the proprio. ``pool="max"`` is the paper's choice (the global max over each level's
  volume). ``pool="local"`` adds the features averaged over the 3x3x3 neighbourhood of the chosen voxel of the last
  level: the gripper orientation, its opening and the path mode depend on what is *there* (a handle, an object's
  edge), not on a global summary (RVT-2 and C2F-ARM read rotation at the predicted location). ``spatial_pool=k``
  adds each level's volume average-pooled to ``k^3`` cells and flattened, which keeps *where* things are (an
  object's elongation gives the gripper yaw; a global max cannot tell).

Q volumes are ``[B, X, Y, Z]`` in the voxel layout of :mod:`nsactor.modules.voxelizer`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from nsactor.modules.conv import PointwiseConv3d
from nsactor.modules.conventions import NUM_ROTATION_BINS
from torch import nn

POOLS = ("max", "local")


_OFFSETS = [(a, b, c) for a in range(3) for b in range(3) for c in range(3)]


class _ShiftSum(torch.autograd.Function):
    """``y [27, B, D, H, W] -> out [B, D, H, W]``, ``out[p] = sum_o y[o, p + offset_o - 1]`` (zero outside): the
    spatial half of a 3x3x3 convolution whose channel half is a matmul."""

    @staticmethod
    def forward(ctx, y_OBDHW: torch.Tensor) -> torch.Tensor:
        _, _, D, H, W = y_OBDHW.shape
        yp = F.pad(y_OBDHW, (1, 1, 1, 1, 1, 1))
        out = yp[0, :, :D, :H, :W].clone()
        for o, (a, b, c) in enumerate(_OFFSETS[1:], 1):
            out += yp[o, :, a:a + D, b:b + H, c:c + W]
        return out

    @staticmethod
    def backward(ctx, g_BDHW: torch.Tensor) -> torch.Tensor:
        B, D, H, W = g_BDHW.shape
        gp = F.pad(g_BDHW, (1, 1, 1, 1, 1, 1))
        grad = g_BDHW.new_empty(len(_OFFSETS), B, D, H, W)
        for o, (a, b, c) in enumerate(_OFFSETS):
            grad[o] = gp[:, 2 - a:2 - a + D, 2 - b:2 - b + H, 2 - c:2 - c + W]
        return grad


def conv3d_to_one_channel(x_BCDHW: torch.Tensor, weight_1C333: torch.Tensor, bias_1: torch.Tensor | None):
    """``F.conv3d(x, weight, bias, padding=1)[:, 0]`` for a 3x3x3 kernel with one output channel, as a channel matmul
    ``C -> 27`` (one column per kernel offset) and a sum of the 27 shifted maps. oneDNN's convolution with a single
    output channel is slow on the CPU: at ``[8, 16, 16^3]`` forward + backward 11.7 ms against 4.9 ms this way, and
    2.2x faster at batch 1 (measured on the 2-core machine; equal within float rounding, tested)."""
    B, C, D, H, W = x_BCDHW.shape
    x_NC = x_BCDHW.movedim(1, -1).reshape(-1, C)
    y = (weight_1C333.reshape(C, 27).t() @ x_NC.t()).view(27, B, D, H, W)
    out = _ShiftSum.apply(y)
    return out + bias_1 if bias_1 is not None else out


def global_max_pool(x_BCDHW: torch.Tensor) -> torch.Tensor:
    """``x.amax(dim=(2, 3, 4))`` ``[B, C]``, as ``max`` over one flattened axis: the same values, and a backward that
    scatters each channel's gradient to one argmax voxel instead of comparing the whole volume with the maximum,
    counting ties and dividing (``AmaxBackward``: 1.6 against 0.3 ms forward + backward at ``[8, 16, 16^3]``,
    measured). Where several voxels tie (an empty region), the gradient goes to one of them instead of being split
    evenly; identical values there come from identical receptive fields, so a convolution's weight gradient is the
    same either way. Channels-last volumes (what the encoders return) are read as a view, without a copy."""
    B, C = x_BCDHW.shape[:2]
    if x_BCDHW.dim() == 5 and x_BCDHW.is_contiguous(memory_format=torch.channels_last_3d):
        return x_BCDHW.movedim(1, -1).reshape(B, -1, C).max(1).values
    return x_BCDHW.reshape(B, C, -1).max(-1).values


@dataclass
class QHeadsConfig:
    """Configuration of :class:`QHeads`.

    Args:
        in_channels: channels ``C`` of every level's feature volume.
        grid_sizes: voxels per side of each translation level (``(100,)`` paper; ``(16, 16)`` coarse-to-fine).
        lang_dim: size of the sentence embedding (384 MiniLM, 512/768 CLIP).
        proprio_dim: PerAct's low-dim state size (4: gripper open, two finger widths, time).
        num_rotation_bins: bins per Euler axis (PerAct 72 = 5 degrees).
        trans_hidden: hidden width of the translation heads (1x1x1 conv, then a 3x3x3 conv to 1).
        hidden: width of the rotation/gripper/collision MLP.
        pool: ``"max"`` (paper) or ``"local"`` (see the module docstring).
        spatial_pool: cells per side of the extra average-pooled features (0: none).
        current_rotation: the heads also read the gripper's current orientation (its PerAct bins, one-hot, into the
            MLP, plus a learned per-axis gain on the current bin added to the rotation logits): most keyframes keep
            the previous keyframe's orientation (a grasp, its lift, the place), which the model can then copy
            instead of re-deriving it from the scene.
    """

    in_channels: int = 128
    grid_sizes: tuple[int, ...] = (100,)
    lang_dim: int = 384
    proprio_dim: int = 4
    num_rotation_bins: int = NUM_ROTATION_BINS
    trans_hidden: int = 64
    hidden: int = 256
    pool: str = "max"
    spatial_pool: int = 0
    current_rotation: bool = False

    def __post_init__(self):
        self.grid_sizes = tuple(self.grid_sizes)
        for name in ("in_channels", "lang_dim", "num_rotation_bins", "trans_hidden", "hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not self.grid_sizes or any(not isinstance(d, int) or d < 2 for d in self.grid_sizes):
            raise ValueError(f"grid_sizes must be one or more ints >= 2, got {self.grid_sizes!r}")
        if not isinstance(self.proprio_dim, int) or self.proprio_dim < 0:
            raise ValueError(f"proprio_dim must be an int >= 0, got {self.proprio_dim!r}")
        if self.pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {self.pool!r}")
        if not isinstance(self.spatial_pool, int) or self.spatial_pool < 0:
            raise ValueError(f"spatial_pool must be an int >= 0, got {self.spatial_pool!r}")


def flat_to_index(flat_B: torch.Tensor, d: int) -> torch.Tensor:
    """Flat voxel index ``[B]`` -> ``(ix, iy, iz)`` ``[B, 3]`` of a ``d^3`` grid."""
    return torch.stack([flat_B // (d * d), (flat_B // d) % d, flat_B % d], dim=-1)


def index_to_flat(index_B3: torch.Tensor, d: int) -> torch.Tensor:
    return (index_B3[..., 0] * d + index_B3[..., 1]) * d + index_B3[..., 2]


def neighbourhood(index_B3: torch.Tensor, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The 27 cells of the 3x3x3 window around each ``(ix, iy, iz)`` of a ``d^3`` grid: their indices ``[B, 27, 3]``
    clamped into the grid, and ``inside [B, 27]`` (False for the cells the clamp moved)."""
    r = torch.arange(-1, 2, device=index_B3.device)
    offsets_K3 = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(27, 3)
    cells_BK3 = index_B3[:, None, :] + offsets_K3[None]
    inside_BK = ((cells_BK3 >= 0) & (cells_BK3 < d)).all(-1)
    return cells_BK3.clamp(0, d - 1), inside_BK


TRANSLATION_DECODES = ("argmax", "local_mean")


def decode_translation(q_BXYZ: torch.Tensor, box_B6: torch.Tensor, mode: str = "argmax") -> torch.Tensor:
    """World position ``[B, 3]`` from a translation Q volume over the box ``(x0, y0, z0, x1, y1, z1)``.

    ``"argmax"``: the centre of the best voxel (PerAct). ``"local_mean"``: the mean of the voxel centres of the
    3x3x3 window around the best voxel, weighted by the softmax of their Q values (cells outside the grid get no
    weight). The window keeps the best voxel's mode (a second peak elsewhere cannot pull the position away) and reads
    the sub-voxel position from the volume's local shape: a label near a voxel face trains both voxels, and the
    mean lands between them instead of a whole voxel off (put_money_in_safe released one 2 cm voxel low on every
    failed training scene, ``docs/experiments.md`` section 6)."""
    if mode not in TRANSLATION_DECODES:
        raise ValueError(f"translation decode must be one of {TRANSLATION_DECODES}, got {mode!r}")
    B, D = q_BXYZ.shape[0], q_BXYZ.shape[-1]
    if q_BXYZ.shape[1:] != (D, D, D) or box_B6.shape != (B, 6):
        raise ValueError(f"expected q [B, D, D, D] and box [B, 6], got {tuple(q_BXYZ.shape)} and {tuple(box_B6.shape)}")
    index_B3 = flat_to_index(q_BXYZ.reshape(B, -1).argmax(-1), D)
    if mode == "argmax":
        cell_B3 = index_B3.float()
    else:
        cells_BW3, inside_BW = neighbourhood(index_B3, D)
        q_BW = q_BXYZ[torch.arange(B, device=q_BXYZ.device)[:, None], cells_BW3[..., 0], cells_BW3[..., 1],
                      cells_BW3[..., 2]]
        w_BW = q_BW.float().masked_fill(~inside_BW, float("-inf")).softmax(-1)
        cell_B3 = (w_BW[..., None] * cells_BW3.float()).sum(1)
    return box_B6[:, :3] + (cell_B3 + 0.5) * (box_B6[:, 3:] - box_B6[:, :3]) / D


def local_features(field_BCDHW: torch.Tensor, index_B: torch.Tensor) -> torch.Tensor:
    """Mean feature ``[B, C]`` over the 3x3x3 neighbourhood of voxel ``index_B`` (flat) inside the grid.

    Gathers the 27 neighbours only (an ``avg_pool3d`` of the whole volume to read one voxel cost 15 ms of a
    150 ms training step, measured)."""
    B, C, D = field_BCDHW.shape[0], field_BCDHW.shape[1], field_BCDHW.shape[-1]
    nbr_BK3, inside_BK = neighbourhood(flat_to_index(index_B.long(), D), D)
    flat_BK = index_to_flat(nbr_BK3, D)
    x_BNC = field_BCDHW.movedim(1, -1).reshape(B, -1, C)  # a view for channels-last memory
    feats_BKC = torch.gather(x_BNC, 1, flat_BK[..., None].expand(-1, -1, C))
    w_BK1 = inside_BK.float()[..., None]
    return (feats_BKC * w_BK1).sum(1) / w_BK1.sum(1)


class QHeads(nn.Module):
    """Translation Q per level and the pooled rotation / gripper / collision Q (unnormalized logits).

    Args:
        cfg: :class:`QHeadsConfig`.

    Examples:
        >>> heads = QHeads(QHeadsConfig(in_channels=8, grid_sizes=(6,), lang_dim=5, hidden=16, trans_hidden=4))
        >>> v = torch.randn(2, 8, 6, 6, 6)
        >>> q = heads.translation(0, v)
        >>> rot, grip, coll = heads.actions([v], q.reshape(2, -1).argmax(-1), torch.randn(2, 5), torch.randn(2, 4))
        >>> tuple(q.shape), tuple(rot.shape), tuple(grip.shape), tuple(coll.shape)
        ((2, 6, 6, 6), (2, 3, 72), (2, 2), (2, 2))
    """

    def __init__(self, cfg: QHeadsConfig):
        super().__init__()
        self.cfg = cfg
        c, h = cfg.in_channels, cfg.hidden
        self.trans = nn.ModuleList(
            nn.Sequential(
                PointwiseConv3d(c, cfg.trans_hidden),  # a channel matmul on the channels-last volume (conv.py)
                nn.LeakyReLU(0.02),  # PerAct's LRELU_SLOPE
                nn.Conv3d(cfg.trans_hidden, 1, 3, padding=1),
            )
            for _ in cfg.grid_sizes
        )
        levels = len(cfg.grid_sizes)
        n_in = levels * c + (c if cfg.pool == "local" else 0)
        n_in += levels * c * cfg.spatial_pool**3 + (3 * cfg.num_rotation_bins if cfg.current_rotation else 0)
        if cfg.current_rotation:
            self.copy_gain = nn.Parameter(torch.zeros(3, 1))
        self.lang_proj = nn.Linear(cfg.lang_dim, h)
        self.mlp = nn.Sequential(
            nn.Linear(n_in + h + cfg.proprio_dim, h),
            nn.SiLU(),
            nn.Linear(h, h),
            nn.SiLU(),
            nn.Linear(h, 3 * cfg.num_rotation_bins + 2 + 2),
        )

    def _check(self, level: int, field_BCDHW: torch.Tensor) -> None:
        c, d = self.cfg.in_channels, self.cfg.grid_sizes[level]
        if field_BCDHW.ndim != 5 or field_BCDHW.shape[1:] != (c, d, d, d):
            raise ValueError(f"level {level} field must be [B, {c}, {d}, {d}, {d}], got {tuple(field_BCDHW.shape)}")

    def translation(self, level: int, field_BCDHW: torch.Tensor) -> torch.Tensor:
        """``[B, C, D, D, D] -> q_trans [B, D, D, D]`` of translation level ``level``."""
        self._check(level, field_BCDHW)
        # channels-last 3D is 2-3x faster for these small-channel 3D convs on CPU (measured, oneDNN)
        x = field_BCDHW.contiguous(memory_format=torch.channels_last_3d)
        mix, act, to_q = self.trans[level]
        return conv3d_to_one_channel(act(mix(x)), to_q.weight, to_q.bias)

    def actions(self, fields: list[torch.Tensor], index_B: torch.Tensor, lang_BL: torch.Tensor,
                proprio_BP: torch.Tensor, current_bins_B3: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(q_rot [B, 3, R], q_open [B, 2], q_collide [B, 2])`` from every level's field (coarse first), the
        flat voxel index ``index_B`` chosen in the last level (the label's in training, the argmax at inference) and,
        with ``cfg.current_rotation``, the gripper's current rotation bins ``current_bins_B3``."""
        cfg = self.cfg
        if len(fields) != len(cfg.grid_sizes):
            raise ValueError(f"expected {len(cfg.grid_sizes)} level fields, got {len(fields)}")
        for level, f in enumerate(fields):
            self._check(level, f)
        B = fields[0].shape[0]
        if lang_BL.shape != (B, cfg.lang_dim):
            raise ValueError(f"lang must be [{B}, {cfg.lang_dim}], got {tuple(lang_BL.shape)}")
        if proprio_BP.shape != (B, cfg.proprio_dim):
            raise ValueError(f"proprio must be [{B}, {cfg.proprio_dim}], got {tuple(proprio_BP.shape)}")
        pooled = [global_max_pool(f) for f in fields]
        if cfg.pool == "local":
            pooled.append(local_features(fields[-1], index_B))
        if cfg.spatial_pool:
            pooled += [F.adaptive_avg_pool3d(f, cfg.spatial_pool).reshape(B, -1) for f in fields]
        r = cfg.num_rotation_bins
        current = None
        if cfg.current_rotation:
            if current_bins_B3 is None or current_bins_B3.shape != (B, 3):
                got = None if current_bins_B3 is None else tuple(current_bins_B3.shape)
                raise ValueError(f"current_bins must be [{B}, 3], got {got}")
            current = F.one_hot(current_bins_B3.long(), r).float()  # [B, 3, R]
            pooled.append(current.reshape(B, -1))
        out = self.mlp(torch.cat([*pooled, self.lang_proj(lang_BL), proprio_BP], dim=-1))
        q_rot = out[:, : 3 * r].reshape(B, 3, r)
        if current is not None:
            q_rot = q_rot + self.copy_gain * current
        return q_rot, out[:, 3 * r : 3 * r + 2], out[:, 3 * r + 2 :]


def greedy_action(
    q_trans_BDDD: torch.Tensor, q_rot_B3R: torch.Tensor, q_open_B2: torch.Tensor, q_collide_B2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Argmax of each Q-function (paper eq. (5), PerAct ``choose_highest_action``).

    Returns:
        ``voxel_index_B3`` (int64 ``(ix, iy, iz)``), ``rot_bins_B3`` (int64), ``open_B`` and
        ``collide_B`` (int64 in {0, 1}).
    """
    if q_trans_BDDD.ndim != 4:
        raise ValueError(f"q_trans must be [B, D, H, W], got {tuple(q_trans_BDDD.shape)}")
    if q_rot_B3R.ndim != 3 or q_rot_B3R.shape[1] != 3:
        raise ValueError(f"q_rot must be [B, 3, R], got {tuple(q_rot_B3R.shape)}")
    B, _, H, W = q_trans_BDDD.shape
    flat_B = q_trans_BDDD.reshape(B, -1).argmax(dim=-1)
    voxel_index_B3 = torch.stack([flat_B // (H * W), (flat_B // W) % H, flat_B % W], dim=-1)
    return voxel_index_B3, q_rot_B3R.argmax(-1), q_open_B2.argmax(-1), q_collide_B2.argmax(-1)
