"""NSactor's training objective as a TorchRL ``LossModule``, and its optimizer.

:class:`NSactorLoss` runs the actor's own ``q_network`` (with the label position as the teacher-forcing input) and
returns ``loss_trans`` (cross-entropy of every translation level), ``loss_rot``, ``loss_open``, ``loss_collide``
(paper eq. (6)), ``loss_recon`` (eq. (3) times ``lambda_recon``: GNFactor rendering of RGB and teacher features on
rays from the extra views) and ``loss_token`` (the auxiliary VAR cross-entropy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from nsactor.envs import keys as K
from nsactor.envs.keys import NERF_VALID, ROT_BINS
from nsactor.modules.feature_field import FeatureField, gather_pixels, sample_rays
from nsactor.modules.q_heads import flat_to_index, index_to_flat
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from .. import keys as A
from .actor import NSactorActor
from .networks import voxel_of

LOSS_KEYS = (A.LOSS_TRANS, A.LOSS_ROT, A.LOSS_OPEN, A.LOSS_COLLIDE, A.LOSS_RECON, A.LOSS_TOKEN)


def translation_index(position_B3: torch.Tensor, bounds, grid_size: int) -> torch.Tensor:
    """PerAct voxel label: flat index of the voxel containing each position (``[B]``, clipped into the grid)."""
    b = torch.as_tensor(bounds, dtype=torch.float32, device=position_B3.device)
    size = (b[3:] - b[:3]) / grid_size
    idx = torch.floor((position_B3.float() - b[:3]) / (size + 1e-12)).long().clamp(0, grid_size - 1)
    return index_to_flat(idx, grid_size)


def soft_cross_entropy(logits_BN: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy against class indices ``[B]`` or a target distribution ``[B, N]``."""
    if target.ndim == 1:
        return F.cross_entropy(logits_BN, target)
    return -(target * F.log_softmax(logits_BN.float(), dim=-1)).sum(-1).mean()


class NSactorLoss(LossModule):
    """Behaviour cloning (eq. (6)) + weighted reconstruction (eq. (3), (7)) + auxiliary VAR token loss.

    Reads (``in_keys``): the actor's inputs (policy cameras, ``proprio``, and ``instruction`` or
    ``lang_embedding``), the labels ``("action", position / rot_bins / gripper_open / ignore_collisions)``, and for
    the reconstruction ``("nerf", rgb / intrinsics / extrinsics / semantic)`` with ``nerf_valid`` when present.
    Writes ``loss_trans``, ``loss_rot``, ``loss_open``, ``loss_collide``, ``loss_recon``, ``loss_token`` and
    accuracy diagnostics (``acc_*``: translation per level, exact and within one voxel; rotation; gripper; collision).
    """

    @dataclass
    class _AcceptedKeys:
        position: tuple = (K.ACTION, K.POSITION)
        rot_bins: tuple = (K.ACTION, ROT_BINS)
        gripper_open: tuple = (K.ACTION, K.GRIPPER_OPEN)
        ignore_collisions: tuple = (K.ACTION, K.IGNORE_COLLISIONS)

    default_keys = _AcceptedKeys

    def __init__(self, actor: NSactorActor, feature_teacher=None, lambda_recon: float | None = None,
                 lambda_token: float | None = None, feature_scale: float | None = None):
        super().__init__()
        self.actor = actor
        self.cfg = actor.cfg
        fc = self.cfg.field_config()
        self.field = FeatureField(fc)
        self.feature_teacher = feature_teacher
        self.lambda_recon = fc.lambda_recon if lambda_recon is None else lambda_recon
        self.lambda_token = self.cfg.lambda_token if lambda_token is None else lambda_token
        # Unit-norm sentence embeddings spread over 384 channels have per-channel size ~1/sqrt(384), so the feature
        # MSE would be ~1000x weaker than with Stable Diffusion features (O(1) per channel); rescale to match.
        self.feature_scale = math.sqrt(self.cfg.feat_dim) if feature_scale is None else feature_scale
        self._keys = self._AcceptedKeys()
        self._out_keys = list(LOSS_KEYS)

    @property
    def in_keys(self) -> list:
        k = self._keys
        return self.actor.prepare.camera_keys + [K.PROPRIO, K.INSTRUCTION, k.position, k.rot_bins, k.gripper_open,
                                                 k.ignore_collisions]

    def _recon(self, td: TensorDictBase, generator=None) -> tuple[torch.Tensor, dict]:
        """GNFactor rendering loss on rays from the extra views of the rows that have them."""
        zero = torch.zeros((), device=td.get(A.VOLUME).device)
        if K.NERF not in td.keys() or self.lambda_recon == 0 or self.feature_teacher is None:
            return zero, {}
        valid = td.get(NERF_VALID).reshape(-1).bool() if NERF_VALID in td.keys() else torch.ones(td.batch_size[0],
                                                                                               dtype=torch.bool)
        if not bool(valid.any()):  # e.g. a batch of demo-augmentation frames only
            return zero, {}
        nerf = td.get(K.NERF)[valid]
        rgb = nerf.get(K.RGB)
        _, _, H, W, _ = rgb.shape
        o, d, view, yx = sample_rays(nerf.get(K.INTRINSICS).float(), nerf.get(K.EXTRINSICS).float(), H, W,
                                     self.field.cfg.rays_per_step, generator)
        target_rgb = gather_pixels(rgb, view, yx).float() / 255.0
        sem = gather_pixels(nerf.get(K.SEMANTIC), view, yx).long()
        target_feat = self.feature_teacher(semantic_VHW=sem) * self.feature_scale
        out = self.field.render(td.get(A.VOLUME)[valid].float(), o, d, generator=generator)
        return self.field.reconstruction_loss(out, target_rgb, target_feat)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._keys
        missing = [key for key in (k.position, k.rot_bins, k.gripper_open, k.ignore_collisions)
                   if key not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"NSactorLoss needs the action labels {missing}; demo batches from "
                           f"nsactor.envs.data.load_demos carry them")
        position = tensordict.get(k.position).float()
        rot_label = tensordict.get(k.rot_bins).long()
        open_label = tensordict.get(k.gripper_open).reshape(-1).long()
        collide_label = tensordict.get(k.ignore_collisions).reshape(-1).long()
        # the actor's own Q-network, with the label position as the teacher-forcing input (not GreedyAction,
        # which would write the action keys)
        td = tensordict.copy()
        td.set(A.TARGET_POSITION, position)
        td = self.actor.q_network(td)
        cfg = self.cfg
        B = td.batch_size[0]
        D = cfg.grid_size
        q_trans = td.get(A.Q_TRANS).reshape(B, -1)
        trans_label = translation_index(position, cfg.bounds, D)
        levels = [(q_trans, trans_label, D)]
        if cfg.fine.grid_size:
            d = cfg.fine.grid_size
            levels.append((td.get(A.Q_TRANS_FINE).reshape(B, -1), voxel_of(position, td.get(A.FINE_BOX), d),
                           d))
        q_rot = td.get(A.Q_ROT)
        q_open, q_collide = td.get(A.Q_OPEN), td.get(A.Q_COLLIDE)
        losses = {
            A.LOSS_TRANS: sum(soft_cross_entropy(q, self._trans_target(label, d)) for q, label, d in levels),
            A.LOSS_ROT: soft_cross_entropy(q_rot.reshape(-1, q_rot.shape[-1]),
                                           self._rot_target(rot_label.reshape(-1), q_rot.shape[-1])) * 3,
            A.LOSS_OPEN: F.cross_entropy(q_open, open_label),
            A.LOSS_COLLIDE: F.cross_entropy(q_collide, collide_label),
        }
        recon, parts = self._recon(td)
        losses[A.LOSS_RECON] = self.lambda_recon * recon
        if A.TOKEN_LOGITS in td.keys():
            # VAR's objective on the observation's own token pyramid: every position predicts its scale's token
            logits, targets = td.get(A.TOKEN_LOGITS), td.get(A.TOKEN_TARGETS)
            losses[A.LOSS_TOKEN] = self.lambda_token * F.cross_entropy(
                logits.reshape(-1, logits.shape[-1]).float(), targets.reshape(-1))
        else:
            losses[A.LOSS_TOKEN] = torch.zeros((), device=q_trans.device)
        with torch.no_grad():
            diag = {}
            for level, (q, label, d) in enumerate(levels):
                name = "acc_trans" if level == 0 else "acc_trans_fine"
                pidx, lidx = flat_to_index(q.argmax(-1), d), flat_to_index(label, d)
                diag[name] = (q.argmax(-1) == label).float().mean()
                diag[name + "_1"] = ((pidx - lidx).abs().amax(-1) <= 1).float().mean()  # within one voxel
            rot_err = (q_rot.argmax(-1) - rot_label).abs()
            rot_err = torch.minimum(rot_err, q_rot.shape[-1] - rot_err)
            diag |= {
                "acc_rot_1": (rot_err <= 1).all(-1).float().mean(),  # every axis within one bin (5 deg)
                "acc_rot": (q_rot.argmax(-1) == rot_label).all(-1).float().mean(),
                "acc_open": (q_open.argmax(-1) == open_label).float().mean(),
                "acc_collide": (q_collide.argmax(-1) == collide_label).float().mean(),
            }
            diag |= {f"recon_{n}": v for n, v in parts.items()}
            if A.TOKEN_LOGITS in td.keys():  # where the branch's signal goes
                diag["acc_token"] = (td.get(A.TOKEN_LOGITS).argmax(-1) == td.get(A.TOKEN_TARGETS)).float().mean()
                v, v_ns = td.get(A.VOLUME).flatten(1), td.get(A.VOLUME_NS).flatten(1)
                diag["vns_ratio"] = (v_ns.norm(dim=-1) / v.norm(dim=-1).clamp_min(1e-12)).mean()  # |v_ns| / |v|
        return TensorDict({**losses, **diag}, batch_size=[])

    def _trans_target(self, label_B: torch.Tensor, D: int) -> torch.Tensor:
        """One-hot (sigma 0) or Gaussian-smoothed distribution over the D^3 voxels around the label voxel."""
        sigma = self.cfg.trans_label_sigma
        if sigma <= 0:
            return label_B
        idx = flat_to_index(label_B, D).float()  # [B, 3]
        grid = torch.arange(D, device=label_B.device, dtype=torch.float32)
        g = [torch.exp(-0.5 * ((grid[None] - idx[:, i, None]) / sigma) ** 2) for i in range(3)]  # [B, D] each
        t = g[0][:, :, None, None] * g[1][:, None, :, None] * g[2][:, None, None, :]
        t = t.reshape(len(label_B), -1)
        return t / t.sum(-1, keepdim=True)

    def _rot_target(self, label_N: torch.Tensor, bins: int) -> torch.Tensor:
        """One-hot (sigma 0) or a wrapped Gaussian over the circular rotation bins."""
        sigma = self.cfg.rot_label_sigma
        if sigma <= 0:
            return label_N
        grid = torch.arange(bins, device=label_N.device, dtype=torch.float32)
        d = (grid[None] - label_N[:, None].float()).abs()
        d = torch.minimum(d, bins - d)
        t = torch.exp(-0.5 * (d / sigma) ** 2)
        return t / t.sum(-1, keepdim=True)

    @staticmethod
    def total(losses: TensorDictBase) -> torch.Tensor:
        return sum(losses.get(k) for k in LOSS_KEYS)


def make_loss(actor: NSactorActor, feature_teacher=None, **kw) -> NSactorLoss:
    return NSactorLoss(actor, feature_teacher, **kw)


def trainable_parameters(module: nn.Module):
    return [p for p in module.parameters() if p.requires_grad]


OPTIMIZERS = ("lamb", "adamw")


def make_optimizer(loss: NSactorLoss, lr: float = 5e-4, weight_decay: float = 1e-6, betas=(0.9, 0.999),
                   name: str = "lamb"):
    """LAMB (You et al.) from timm, PerAct/GNFactor's optimizer and settings (lr 5e-4, weight decay 1e-6), or AdamW.

    LAMB scales each layer's Adam step to ``lr`` times the layer's weight norm, so its ``lr`` is a *relative* step
    per update: the right value for a few thousand steps from scratch is far above PerAct's 5e-4 for 600k steps
    (``docs/experiments.md``)."""
    if name not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {name!r}")
    if name == "adamw":
        return torch.optim.AdamW(trainable_parameters(loss), lr=lr, weight_decay=weight_decay, betas=betas)
    from timm.optim import Lamb

    # foreach: the multi-tensor update (timm enables it only on CUDA by default)
    return Lamb(trainable_parameters(loss), lr=lr, weight_decay=weight_decay, betas=betas, foreach=True)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return int(sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only))
