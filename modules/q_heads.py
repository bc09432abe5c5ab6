"""Action heads: the neural action field ``v (+ v_ns)`` -> PerAct's four Q-functions (paper eq. (5)).

- Conditioning: FiLM on the volume's channels from (language embedding, proprio), so even the baseline
  without the next-scale transformer branch is language-conditioned. The FiLM MLP's last layer starts at
  zero (``gamma = beta = 0``, the identity), as in FiLM-style conditioning of pretrained trunks.
- Translation: a small Conv3d head (1x1x1 mix, then 3x3x3 to one channel) on the conditioned volume,
  one Q value per voxel (PerAct's 1M-way classification at D=100).
- Rotation (3 x 72 Euler bins), gripper open (2), collision (2): the paper aggregates with max-pooling
  and linear layers. We pool two ways and concatenate: the global max over the grid (the paper's
  choice) and the features averaged under ``softmax(Q_trans)`` over the voxels (``pool="max_attn"``,
  default), i.e. a soft "features at the chosen voxel" (the softmax is detached, so these losses train
  the features, not the translation head). The second matters for keyframe
  actions because the gripper orientation depends on *where* it goes (RVT-2 and C2F-ARM read rotation at
  the predicted location). ``pool="max"`` is the paper's plain variant. The pooled features, a
  projection of the language embedding and the proprio go through a 2-layer MLP.

Q volumes are ``[B, X, Y, Z]`` in the voxel layout of :mod:`nsactor.modules.voxelizer`, so
:func:`greedy_action`'s voxel index is directly the ``(ix, iy, iz)`` of
:func:`nsactor.envs.geometry.voxel_index_to_point`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from nsactor.envs.geometry import NUM_ROTATION_BINS
from torch import nn


@dataclass
class QHeadsConfig:
    """Configuration of :class:`QHeads`.

    Args:
        in_channels: channels ``C`` of the action field.
        grid_size: voxels per side ``D``.
        lang_dim: size of the sentence embedding (384 MiniLM, 512/768 CLIP).
        proprio_dim: PerAct's low-dim state size (4: gripper open, two finger widths, time).
        num_rotation_bins: bins per Euler axis (PerAct 72 = 5 degrees).
        trans_hidden: hidden width of the translation head (1x1x1 conv, then a 3x3x3 conv to 1).
        hidden: width of the FiLM MLP and of the rotation/gripper/collision MLP.
        pool: ``"max_attn"`` (global max + Q_trans-softmax pooling), ``"max"`` (global max only) or
            ``"max_local"`` (global max + the features around the target voxel; see :meth:`QHeads.forward`).
        fusion_depth: transformer layers of the language-volume fusion block (0: none). The block patchifies the
            conditioned volume (``fusion_patch``^3 voxels per token), runs self-attention over the patch tokens plus
            a language and a proprio token (the role PerAct's/GNFactor's Perceiver plays before their Q-heads),
            and adds the result back at full resolution (zero-initialized, so it starts as the identity).
        fusion_width, fusion_patch, fusion_heads: width, patch side and heads of that block.
    """

    in_channels: int = 128
    grid_size: int = 100
    lang_dim: int = 384
    proprio_dim: int = 4
    num_rotation_bins: int = NUM_ROTATION_BINS
    trans_hidden: int = 64
    hidden: int = 256
    pool: str = "max_attn"
    fusion_depth: int = 0
    fusion_width: int = 64
    fusion_patch: int = 4
    fusion_heads: int = 4

    def __post_init__(self):
        for name in ("in_channels", "grid_size", "lang_dim", "num_rotation_bins", "trans_hidden", "hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.fusion_depth and self.grid_size % self.fusion_patch:
            raise ValueError(f"grid_size {self.grid_size} must be divisible by fusion_patch {self.fusion_patch}")
        if not isinstance(self.proprio_dim, int) or self.proprio_dim < 0:
            raise ValueError(f"proprio_dim must be an int >= 0, got {self.proprio_dim!r}")
        if self.pool not in ("max", "max_attn", "max_local"):
            raise ValueError(f"pool must be 'max', 'max_attn' or 'max_local', got {self.pool!r}")


class VolumeLanguageFusion(nn.Module):
    """Self-attention over volume patch tokens, a language token and a proprio token; residual at full resolution.

    ``[B, C, D, D, D] -> [B, C, D, D, D]``: patchify (a ``p^3``-stride conv, PerAct's 5^3 patches), add learned
    positions, run ``depth`` pre-norm transformer layers together with the conditioning tokens, then unpatchify
    with a linear layer (pixel-shuffle) whose weights start at zero.
    """

    def __init__(self, cfg: QHeadsConfig):
        super().__init__()
        c, w, p, d = cfg.in_channels, cfg.fusion_width, cfg.fusion_patch, cfg.grid_size
        self.p, self.n_side = p, d // p
        self.patchify = nn.Conv3d(c, w, p, stride=p)
        self.pos = nn.Parameter(torch.zeros(1, self.n_side**3, w))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.lang = nn.Linear(cfg.lang_dim, w)
        self.proprio = nn.Linear(max(cfg.proprio_dim, 1), w)
        layer = nn.TransformerEncoderLayer(w, cfg.fusion_heads, 4 * w, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.fusion_depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(w)
        self.unpatchify = nn.Linear(w, c * p**3)
        nn.init.zeros_(self.unpatchify.weight)
        nn.init.zeros_(self.unpatchify.bias)

    def forward(self, x_BCDHW: torch.Tensor, lang_BL: torch.Tensor, proprio_BP: torch.Tensor) -> torch.Tensor:
        B, C = x_BCDHW.shape[:2]
        n, p = self.n_side, self.p
        tok = self.patchify(x_BCDHW).flatten(2).transpose(1, 2) + self.pos  # [B, n^3, w]
        cond = [self.lang(lang_BL)[:, None], self.proprio(proprio_BP if proprio_BP.shape[-1] else
                                                          proprio_BP.new_zeros(B, 1))[:, None]]
        h = self.blocks(torch.cat(cond + [tok], dim=1))[:, 2:]
        up = self.unpatchify(self.norm(h))  # [B, n^3, C p^3]
        up = up.view(B, n, n, n, C, p, p, p).permute(0, 4, 1, 5, 2, 6, 3, 7).reshape(B, C, n * p, n * p, n * p)
        return x_BCDHW + up


class QHeads(nn.Module):
    """``(field [B, C, D, D, D], lang [B, L], proprio [B, P]) -> (q_trans [B, D, D, D], q_rot [B, 3, R],
    q_open [B, 2], q_collide [B, 2])`` (unnormalized logits; the loss applies softmax-CE).

    Args:
        cfg: :class:`QHeadsConfig`.

    Examples:
        >>> heads = QHeads(QHeadsConfig(in_channels=8, grid_size=6, lang_dim=5, hidden=16, trans_hidden=4))
        >>> q = heads(torch.randn(2, 8, 6, 6, 6), torch.randn(2, 5), torch.randn(2, 4))
        >>> [tuple(t.shape) for t in q]
        [(2, 6, 6, 6), (2, 3, 72), (2, 2), (2, 2)]
    """

    def __init__(self, cfg: QHeadsConfig):
        super().__init__()
        self.cfg = cfg
        c, h = cfg.in_channels, cfg.hidden
        cond_dim = cfg.lang_dim + cfg.proprio_dim
        # 1. FiLM from (language, proprio): per-channel scale and shift, identity at init
        self.film = nn.Sequential(nn.Linear(cond_dim, h), nn.SiLU(), nn.Linear(h, 2 * c))
        nn.init.zeros_(self.film[-1].weight)
        nn.init.zeros_(self.film[-1].bias)
        # 2. translation: 1x1x1 channel mix, then a 3x3x3 conv to one Q per voxel (PerAct's trans_decoder
        #    is a 3x3x3 conv to 1 channel). Mixing first keeps the 3x3x3 conv at 1 output channel: at
        #    C=128, D=100 that is ~10 GMAC instead of ~221 GMAC for a 3x3x3 conv 128 -> 64 (measured).
        self.fusion = VolumeLanguageFusion(cfg) if cfg.fusion_depth else None
        self.trans = nn.Sequential(
            nn.Conv3d(c, cfg.trans_hidden, 1),
            nn.LeakyReLU(0.02),  # PerAct's LRELU_SLOPE
            nn.Conv3d(cfg.trans_hidden, 1, 3, padding=1),
        )
        # 3. rotation / gripper / collision from pooled features + language + proprio
        n_pool = 1 if cfg.pool == "max" else 2
        self.lang_proj = nn.Linear(cfg.lang_dim, h)
        self.mlp = nn.Sequential(
            nn.Linear(n_pool * c + h + cfg.proprio_dim, h),
            nn.SiLU(),
            nn.Linear(h, h),
            nn.SiLU(),
            nn.Linear(h, 3 * cfg.num_rotation_bins + 2 + 2),
        )

    def forward(
        self, field_BCDHW: torch.Tensor, lang_BL: torch.Tensor, proprio_BP: torch.Tensor,
        target_index_B: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``target_index_B`` (flat voxel index, ``pool="max_local"`` only): where to read the local features;
        the label's voxel in training (teacher forcing, as C2F-ARM / RVT-2 read rotation at the ground-truth
        location), the argmax of ``q_trans`` when omitted (inference)."""
        cfg = self.cfg
        c, d = cfg.in_channels, cfg.grid_size
        if field_BCDHW.ndim != 5 or field_BCDHW.shape[1:] != (c, d, d, d):
            raise ValueError(f"field must be [B, {c}, {d}, {d}, {d}], got {tuple(field_BCDHW.shape)}")
        B = field_BCDHW.shape[0]
        if lang_BL.shape != (B, cfg.lang_dim):
            raise ValueError(f"lang must be [{B}, {cfg.lang_dim}], got {tuple(lang_BL.shape)}")
        if proprio_BP.shape != (B, cfg.proprio_dim):
            raise ValueError(f"proprio must be [{B}, {cfg.proprio_dim}], got {tuple(proprio_BP.shape)}")

        # channels-last 3D is 2-3x faster for these small-channel 3D convs on CPU (measured, oneDNN)
        field_BCDHW = field_BCDHW.contiguous(memory_format=torch.channels_last_3d)
        gamma_BC, beta_BC = self.film(torch.cat([lang_BL, proprio_BP], dim=-1)).chunk(2, dim=-1)
        # x = field * (1 + gamma) + beta in one pass (the volume is large; these ops are memory bound)
        x = torch.addcmul(beta_BC.view(B, c, 1, 1, 1), field_BCDHW, 1.0 + gamma_BC.view(B, c, 1, 1, 1))
        if self.fusion is not None:
            x = self.fusion(x, lang_BL, proprio_BP).contiguous(memory_format=torch.channels_last_3d)

        q_trans_BDDD = self.trans(x).squeeze(1)

        x_BNC = x.movedim(1, -1).reshape(B, -1, c)  # a view for channels-last memory
        pooled = [x_BNC.amax(dim=1)]
        if cfg.pool == "max_attn":
            # Detached: the rotation/gripper losses read where the translation head looks, but must not
            # reshape the translation distribution (that is the translation CE's job).
            attn_B1N = torch.softmax(q_trans_BDDD.detach().reshape(B, 1, -1), dim=-1)
            pooled.append(torch.bmm(attn_B1N, x_BNC).squeeze(1))
        elif cfg.pool == "max_local":
            # Features averaged over the 3x3x3 neighbourhood of the target voxel: the gripper orientation, opening
            # and path mode depend on what is *there* (a handle, an object's edge), not on a global summary.
            if target_index_B is None:
                target_index_B = q_trans_BDDD.detach().reshape(B, -1).argmax(-1)
            local = torch.nn.functional.avg_pool3d(x, 3, stride=1, padding=1, count_include_pad=False)
            local_BNC = local.movedim(1, -1).reshape(B, -1, c)
            pooled.append(local_BNC[torch.arange(B, device=x.device), target_index_B.long()])
        out = self.mlp(torch.cat([*pooled, self.lang_proj(lang_BL), proprio_BP], dim=-1))
        r = cfg.num_rotation_bins
        q_rot_B3R = out[:, : 3 * r].reshape(B, 3, r)
        q_open_B2 = out[:, 3 * r : 3 * r + 2]
        q_collide_B2 = out[:, 3 * r + 2 :]
        return q_trans_BDDD, q_rot_B3R, q_open_B2, q_collide_B2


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
