"""The plain ``nn.Module``s behind the actor's three stages (tensor in, tensor out; :mod:`.actor` gives them keys).

Data flow (paper Fig. 2; ``D`` voxels per side, ``C`` feature channels; the ``cpu`` preset adds a fine level):

1. :class:`NSactorEncoder`: the instruction (raw or whitened) and the proprio (with the time code) give a condition
   ``MLP(lang, proprio)`` that FiLM-conditions every encoder level; the point cloud voxelized in the scene bounds is
   encoded by a 3D UNet into the feature volume ``v [B, C, D, D, D]``.
2. :class:`NextScaleRefiner` (``predictor="var"``): the condenser maps ``v`` to a map ``[B, 3, M, M]`` (a bird's-eye
   projection of the voxel colours plus a learned residual), the frozen multi-scale VQVAE encodes it into token
   maps ``r_1..r_K`` (the targets of the auxiliary VAR loss) and the teacher-forcing input, the next-scale
   transformer (language = start token and AdaLN condition) predicts every scale's logits, their softmax gives
   *soft* code embeddings accumulated into ``f_hat`` by the quantizer, the VQVAE decoder maps ``f_hat`` back to a
   map and the expander lifts it to ``v_ns``; the neural action field is ``v + v_ns``. The ablation
   (``predictor="none"``) has no refiner: the heads read ``v``.
3. :class:`CascadeHeads`: ``q_trans [B, D, D, D]`` from the field; with a fine level (C2F-ARM's cascade) a cube of
   half-size ``fine.half_size`` around the chosen coarse voxel (the label's coarse voxel, jittered, in training;
   the argmax at inference) is re-voxelized at ``fine.grid_size^3`` and encoded by a second FiLM-conditioned UNet
   (its condition also carries the coarse field's global features), giving ``q_trans_fine [B, d, d, d]`` and
   ``fine_box [B, 6]``. Rotation / gripper / collision Q (``q_rot [B, 3, 72]``, ``q_open [B, 2]``,
   ``q_collide [B, 2]``) are read from the last level's features at its chosen voxel plus pooled features of every
   level.

Why soft tokens: the paper decodes "the discrete token map at the final scale"; a hard argmax has no gradient, so
the behaviour-cloning loss would never reach the transformer. The refiner decodes the expected embedding
``softmax(logits / tau) @ codebook`` of every scale instead (``tau = token_temperature``); the VAR cross-entropy on
the observation's own tokens (``loss_token``) keeps the logits a calibrated token predictor. Every scale's input
comes from the observation (teacher forcing with its own tokens at train *and* test time; the KV-cached path at
inference gives the same logits), so the observation drives the prediction.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from nsactor.modules.condenser import DimensionCondenser, DimensionExpander, birds_eye_view
from nsactor.modules.language import VocabularyWhitening
from nsactor.modules.next_scale_transformer import NextScaleTransformer
from nsactor.modules.proprio import ProprioEncoding
from nsactor.modules.q_heads import QHeads, flat_to_index, global_max_pool, index_to_flat
from nsactor.modules.unet3d import UNet3D
from nsactor.modules.voxelizer import NUM_VOXEL_CHANNELS, Voxelizer
from nsactor.modules.vqvae import MultiScaleVQVAE
from torch import nn

from .config import NSactorConfig


def coarse_voxel_centre(position_B3: torch.Tensor, lo_3: torch.Tensor, hi_3: torch.Tensor, d: int) -> torch.Tensor:
    """Centre ``[B, 3]`` of the voxel of a ``d^3`` grid over ``[lo, hi]`` that contains each position (clipped into
    the grid): where the fine cube of a label position is centred (:meth:`CascadeHeads.fine_box` before its
    jitter)."""
    size = (hi_3 - lo_3) / d
    idx = torch.floor((position_B3.float() - lo_3) / size).long().clamp(0, d - 1)
    return lo_3 + (idx.float() + 0.5) * size


def voxel_of(position_B3: torch.Tensor, box_B6: torch.Tensor, d: int) -> torch.Tensor:
    """Flat index ``[B, ...]`` of the voxel of each ``position [B, ..., 3]`` in a ``d^3`` grid over each item's box
    (clipped into it)."""
    box = box_B6.view(box_B6.shape[0], *([1] * (position_B3.ndim - 2)), 6)
    lo, hi = box[..., :3], box[..., 3:]
    idx = torch.floor((position_B3.float() - lo) / ((hi - lo) / d)).long().clamp(0, d - 1)
    return index_to_flat(idx, d)


class NSactorEncoder(nn.Module):
    """Points, colours, instruction embedding and proprio -> what every later stage reads.

    ``forward(points [B, N, 3], colors [B, N, 3], lang [B, L], proprio [B, 4])`` returns ``(lang_features [B, L],
    proprio_features [B, P], condition [B, cond_dim] (only when cond_dim > 0), voxels [B, 10, D, D, D],
    volume [B, C, D, D, D])``.
    """

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.lang_norm == "whiten":
            self.lang_norm = VocabularyWhitening(cfg.lang_whitening_config())
        self.proprio_enc = ProprioEncoding(cfg.proprio_config())
        if cfg.cond_dim:
            self.cond = nn.Sequential(nn.Linear(cfg.lang_dim + self.proprio_enc.cfg.out_dim, cfg.cond_dim), nn.SiLU(),
                                      nn.Linear(cfg.cond_dim, cfg.cond_dim))
        self.voxelizer = Voxelizer(cfg.voxelizer_config(0))
        self.unet = UNet3D(cfg.unet_config())

    def language(self, lang_BL: torch.Tensor) -> torch.Tensor:
        """The sentence embedding as the layers read it (``lang_norm``: raw or whitened)."""
        return self.lang_norm(lang_BL) if self.cfg.lang_norm == "whiten" else lang_BL

    def forward(self, points: torch.Tensor, colors: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor):
        lang = self.language(lang)  # every reader of the instruction (FiLM condition, heads, transformer) sees it
        proprio = self.proprio_enc(proprio)  # and every reader of the proprio (condition, heads) its encoding
        cond = self.cond(torch.cat([lang, proprio], dim=-1)) if self.cfg.cond_dim else None
        voxels = self.voxelizer(points, colors)
        v = self.unet(voxels, cond)
        return (lang, proprio) + ((cond,) if cond is not None else ()) + (voxels, v)


class NextScaleRefiner(nn.Module):
    """The next-scale branch: ``forward(volume, voxels, lang) -> (action_field, v_ns, token logits [B, L, V], token
    targets [B, L])`` with ``action_field = volume + v_ns`` (condenser -> frozen multi-scale VQVAE -> next-scale
    transformer -> soft ``f_hat`` -> VQVAE decoder -> expander -> skip).

    ``use_kv_cache`` (inference only) runs the transformer scale by scale with its KV cache instead of one
    block-causally masked pass; the logits are the same (tested)."""

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        self.use_kv_cache = cfg.kv_cache
        cc = cfg.condenser_config()
        self.condenser = DimensionCondenser(cc)
        # The condenser adds a learned residual to a bird's-eye projection of the voxel colours (the maps the
        # tokenizer is pretrained on); it starts at zero so training begins from maps the tokenizer knows.
        nn.init.zeros_(self.condenser.out.weight)
        nn.init.zeros_(self.condenser.out.bias)
        self.expander = DimensionExpander(cc)
        self.tokenizer = MultiScaleVQVAE(cfg.vqvae)
        self.tokenizer.requires_grad_(False)  # frozen, as the paper freezes VAR's pretrained VQVAE
        self.transformer = NextScaleTransformer(cfg.transformer)

    def train(self, mode: bool = True):
        super().train(mode)
        self.tokenizer.eval()  # frozen: GroupNorm/dropout in eval mode, no EMA updates
        return self

    def condensed_map(self, v: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
        bev = birds_eye_view(voxels, self.cfg.map_size, features=self.cfg.voxel_features)
        return (bev + self.condenser(v)).clamp(-1.0, 1.0)

    def forward(self, volume: torch.Tensor, voxels: torch.Tensor, lang: torch.Tensor):
        q = self.tokenizer.quantize
        f = self.tokenizer.encode_features(self.condensed_map(volume, voxels))
        teacher = q.encode_teacher_input(f)
        if self.use_kv_cache and not self.training:  # scale by scale with the KV cache, same inputs as teacher forcing
            inputs = q.split_scales(teacher.x_BLCv_wo_first_l, include_first=False)
            logits = torch.cat(self.transformer.forward_cached(lang, inputs), dim=1)
        else:
            logits = self.transformer(lang, teacher.x_BLCv_wo_first_l)
        probs = F.softmax(logits.float() / self.cfg.token_temperature, dim=-1)
        if self.cfg.token_mode == "hard":  # the argmax code's embedding; gradient as if soft (straight-through)
            hard = F.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs)
            probs = hard + probs - probs.detach()
        f_hat = q.soft_fhat(probs)
        v_ns = self.expander(self.tokenizer.fhat_to_images(f_hat, clamp=False))
        targets = torch.cat([i.reshape(i.shape[0], -1) for i in teacher.indices], dim=1)
        return volume + v_ns, v_ns, logits, targets


class CascadeHeads(nn.Module):
    """The translation cascade and the Q-heads: the coarse translation Q, (with a fine level) the fine cube, its
    re-voxelization and encoder and the fine translation Q, then rotation / gripper / collision Q.

    ``forward(field, lang, proprio, points=None, colors=None, cond=None, target_position=None,
    current_rot_bins=None)`` returns ``(q_trans, [q_trans_fine, fine_box,] q_rot, q_open, q_collide)``.
    ``target_position`` (training only) is the label position: it places the fine cube and the heads' local
    read-out (teacher forcing); without it each level's argmax decides.
    """

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.fine.grid_size:
            self.fine_voxelizer = Voxelizer(cfg.voxelizer_config(1))
            fine_in = cfg.fine_in_channels()  # the voxels' channels, then the coarse ones
            self.fine_encoder = UNet3D(cfg.unet_config(fine_in, fine_in - NUM_VOXEL_CHANNELS))
            if cfg.fine.context and cfg.cond_dim:
                self.fine_context = nn.Linear(cfg.feature_channels, cfg.cond_dim)
        self.q_heads = QHeads(cfg.heads)
        b = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("_lo", b[:3], persistent=False)
        self.register_buffer("_hi", b[3:], persistent=False)

    def fine_box(self, q_coarse_BDDD: torch.Tensor, target_B3: torch.Tensor | None) -> torch.Tensor:
        """The fine cube ``[B, 6]`` (min xyz, max xyz): around the label's coarse voxel (+ jitter when training)
        if a target is given, else around the coarse argmax."""
        B, d = q_coarse_BDDD.shape[0], self.cfg.grid_size
        if target_B3 is not None:
            centre = coarse_voxel_centre(target_B3, self._lo, self._hi, d)
        else:
            idx = flat_to_index(q_coarse_BDDD.reshape(B, -1).argmax(-1), d)
            centre = self._lo + (idx.float() + 0.5) * ((self._hi - self._lo) / d)
        if target_B3 is not None and self.training and self.cfg.fine.jitter > 0:
            centre = centre + (torch.rand(B, 3, device=centre.device) * 2.0 - 1.0) * self.cfg.fine.jitter
        h = self.cfg.fine.half_size
        return torch.cat([centre - h, centre + h], dim=-1)

    def coarse_at_fine(self, coarse_BCDDD: torch.Tensor, box_B6: torch.Tensor) -> torch.Tensor:
        """The coarse volume's values at the centres of the fine voxels (the coarse voxel containing each; outside
        the scene the nearest one): ``[B, C, D, D, D]`` coarse -> ``[B, C, d, d, d]`` over each fine box."""
        B, C, D = coarse_BCDDD.shape[0], coarse_BCDDD.shape[1], self.cfg.grid_size
        d = self.cfg.fine.grid_size
        lo, hi = box_B6[:, None, :3], box_B6[:, None, 3:]
        ar = (torch.arange(d, device=box_B6.device, dtype=torch.float32) + 0.5) / d
        unit = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(1, -1, 3)  # [1, d^3, 3]
        centres_BN3 = lo + unit * (hi - lo)
        flat_BN = voxel_of(centres_BN3, torch.cat([self._lo, self._hi]).expand(B, 6), D)
        x_BNC = coarse_BCDDD.movedim(1, -1).reshape(B, -1, C)
        out = torch.gather(x_BNC, 1, flat_BN[..., None].expand(-1, -1, C))  # [B, d^3, C]
        # [B, d, d, d, C] in memory: channels_last_3d, what the encoder runs in
        return out.view(B, d, d, d, C).permute(0, 4, 1, 2, 3)

    def fine_level(self, field: torch.Tensor, q_trans: torch.Tensor, points, colors, cond,
                   target_position: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The fine cube around the coarse choice and its encoded volume.

        Returns ``(fine_box [B, 6], v_fine [B, C, d, d, d])``."""
        cfg = self.cfg
        B = field.shape[0]
        box = self.fine_box(q_trans.detach(), target_position)
        fine_voxels = self.fine_voxelizer(points, colors, boxes_B6=box)
        extra = None
        if cfg.fine.coarse_features:
            # the coarse Q as a heat map in [0, 1] (1 at the coarse argmax), detached: raw logits grow without
            # bound as the coarse cross-entropy falls and swamped the fine input (every head got worse, experiments I1)
            p = torch.softmax(q_trans.detach().reshape(B, -1), dim=-1)
            heat = (p / p.amax(-1, keepdim=True)).view_as(q_trans).unsqueeze(1)
            extra = self.coarse_at_fine(torch.cat([field, heat], dim=1), box)  # after the voxels' channels
        cond_fine = cond
        if cond is not None and cfg.fine.context:
            cond_fine = cond + self.fine_context(global_max_pool(field))
        return box, self.fine_encoder(fine_voxels, cond_fine, extra)

    def forward(self, field: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor, points=None, colors=None,
                cond=None, target_position: torch.Tensor | None = None, current_rot_bins: torch.Tensor | None = None):
        cfg = self.cfg
        B = field.shape[0]
        q_trans = self.q_heads.translation(0, field)
        fields, outs = [field], [q_trans]
        box, q_last, d_last = torch.cat([self._lo, self._hi]).expand(B, 6), q_trans, cfg.grid_size
        if cfg.fine.grid_size:
            box, v_fine = self.fine_level(field, q_trans, points, colors, cond, target_position)
            q_last, d_last = self.q_heads.translation(1, v_fine), cfg.fine.grid_size
            fields.append(v_fine)
            outs += [q_last, box]
        if target_position is not None:  # teacher forcing: read the heads' local features at the label voxel
            index = voxel_of(target_position, box, d_last)
        else:
            index = q_last.detach().reshape(B, -1).argmax(-1)
        return tuple(outs) + tuple(self.q_heads.actions(fields, index, lang, proprio, current_rot_bins))
