"""NSactor as a TorchRL actor and loss.

Data flow (paper Fig. 2; shapes per preset, ``D`` voxels per side, ``C`` feature channels):

1. :class:`PrepareInputs` — policy cameras (RGB-D, intrinsics, extrinsics) -> world points -> PerAct voxel
   grid ``voxels [B, 10, D, D, D]``; instruction string -> sentence embedding ``lang_embedding [B, L]``
   (cached per string); proprio passes through.
2. :class:`NSactorNet` — ``v = UNet3D(voxels)`` ``[B, C, D, D, D]``. With ``predictor="var"``: the condenser
   maps ``v`` to ``map [B, 3, M, M]`` (a bird's-eye projection of the voxel colours plus a learned residual),
   the frozen multi-scale VQVAE encodes it to token maps ``r_1..r_K`` (the targets of the auxiliary VAR loss)
   and the teacher-forcing input, the next-scale transformer (language token = start token and AdaLN
   condition) predicts the logits of every scale, their softmax gives *soft* code embeddings accumulated into
   ``f_hat`` by the quantizer, the VQVAE decoder maps ``f_hat`` back to a map and the expander lifts it to
   ``v_ns [B, C, D, D, D]``; the neural action field is ``v + v_ns``. With ``predictor="none"`` (the
   GNFactor-like ablation) the field is ``v``. Q-heads give ``q_trans [B, D, D, D]``, ``q_rot [B, 3, 72]``,
   ``q_open [B, 2]``, ``q_collide [B, 2]``.
3. :class:`GreedyAction` — argmax of each Q back to a keyframe action (voxel centre, PerAct bins -> quaternion).

Why soft tokens: the paper decodes "the discrete token map at the final scale"; a hard argmax has no gradient,
so the behaviour-cloning loss would never reach the transformer. We decode the expected embedding
``softmax(logits / tau) @ codebook`` of every scale instead (``tau = token_temperature``); the VAR
cross-entropy on the observation's own tokens (``loss_token``) keeps the logits a calibrated token predictor.
Because every scale's input comes from the observation (teacher forcing with the observation's tokens at train
*and* test time, the KV-cached path at inference), the observation drives the prediction: changing it changes
``v_ns``. See ``docs/design.md``.

:class:`NSactorLoss` (TorchRL ``LossModule``) returns ``loss_trans``, ``loss_rot``, ``loss_open``,
``loss_collide`` (paper eq. (6), cross-entropies), ``loss_recon`` (eq. (3) times ``lambda_recon``, GNFactor
rendering of RGB and teacher features on rays from the extra views) and ``loss_token`` (auxiliary VAR CE).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from nsactor.envs import keys as K
from nsactor.envs.dataset import INSTRUCTION_ID, NERF_VALID, ROT_BINS
from nsactor.envs.geometry import NUM_ROTATION_BINS, ROTATION_RESOLUTION_DEG, SCENE_BOUNDS, discrete_euler_to_quat
from nsactor.modules.condenser import CondenserConfig, DimensionCondenser, DimensionExpander, birds_eye_view
from nsactor.modules.feature_field import FeatureField, FeatureFieldConfig, gather_pixels, sample_rays
from nsactor.modules.next_scale_transformer import NextScaleTransformer, NextScaleTransformerConfig
from nsactor.modules.q_heads import QHeads, QHeadsConfig
from nsactor.modules.unet3d import UNet3D, UNet3DConfig
from nsactor.modules.voxelizer import Voxelizer, VoxelizerConfig
from nsactor.modules.vqvae import MultiScaleVQVAE, VQVAEConfig
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.objectives import LossModule

from . import keys as A

VOLUME = "volume"  # [B, C, D, D, D] encoder output v (read by the reconstruction loss)
PREDICTORS = ("var", "none")
LOSS_KEYS = (A.LOSS_TRANS, A.LOSS_ROT, A.LOSS_OPEN, A.LOSS_COLLIDE, A.LOSS_RECON, A.LOSS_TOKEN)


# ======================================================================================
# Config
# ======================================================================================
@dataclass
class NSactorConfig:
    """Every size of the model in one place; the module configs are derived from it (a preset is just values).

    Args:
        grid_size: voxels per side ``D`` (paper / PerAct 100).
        feature_channels: channels ``C`` of the volume ``v`` (paper / GNFactor 128).
        unet_channels: the UNet's per-level widths (GNFactor 8/16/32/64).
        map_size: side of the condensed 2D map ``M`` (paper 256).
        predictor: ``"var"`` (NSactor) or ``"none"`` (the GNFactor-like ablation, no condenser/VQVAE/transformer).
        vqvae: tokenizer config (its image size must equal ``map_size``).
        transformer: next-scale transformer config (vocabulary / latent channels / scales follow ``vqvae``).
        lang_dim: sentence-embedding size (MiniLM 384; CLIP 512/768).
        feat_dim: size of the 2D feature teacher's embedding regressed by the field.
        heads_hidden, heads_trans_hidden, heads_pool: Q-head sizes (see :class:`QHeadsConfig`).
        field: feature-field settings other than the sizes above.
        token_temperature: softmax temperature of the soft token embeddings.
        lambda_token: weight of the auxiliary VAR cross-entropy.
        trans_label_sigma, rot_label_sigma: standard deviation (voxels / bins) of Gaussian-smoothed targets
            for the translation and rotation cross-entropies (RVT-style heatmap targets); 0 keeps PerAct's
            one-hot targets. The smoothed targets tell the model how far off a wrong voxel is, which matters
            when a CPU budget allows only thousands of steps.
        cameras: policy cameras fused into the voxel grid (GNFactor/NSactor: front only).
        bounds: scene bounds (PerAct).
    """

    grid_size: int = 100
    feature_channels: int = 128
    unet_channels: tuple[int, int, int, int] = (8, 16, 32, 64)
    map_size: int = 256
    predictor: str = "var"
    vqvae: VQVAEConfig = field(default_factory=VQVAEConfig)
    transformer: NextScaleTransformerConfig = field(default_factory=NextScaleTransformerConfig.paper)
    lang_dim: int = 384
    feat_dim: int = 384
    heads_hidden: int = 256
    heads_trans_hidden: int = 64
    heads_pool: str = "max_attn"
    fusion_depth: int = 0
    fusion_width: int = 64
    fusion_patch: int = 4
    condenser_hidden: int = 64
    condenser_reduced: int = 8
    field: FeatureFieldConfig = field(default_factory=FeatureFieldConfig.paper)
    token_temperature: float = 1.0
    lambda_token: float = 0.1
    trans_label_sigma: float = 0.0  # voxels; 0 = PerAct's one-hot translation target
    rot_label_sigma: float = 0.0  # bins; 0 = one-hot rotation targets
    cameras: tuple[str, ...] = ("front",)
    bounds: tuple[float, ...] = SCENE_BOUNDS

    def __post_init__(self):
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, got {self.predictor!r}")
        if self.predictor == "var" and self.vqvae.image_size != self.map_size:
            raise ValueError(f"vqvae.image_size ({self.vqvae.image_size}) must equal map_size ({self.map_size})")
        t, q = self.transformer, self.vqvae
        if self.predictor == "var" and (t.vocab_size != q.vocab_size or t.z_channels != q.z_channels
                                        or tuple(t.patch_nums) != tuple(q.patch_nums)):
            raise ValueError("transformer vocab_size / z_channels / patch_nums must match the vqvae's")
        if t.cond_dim != self.lang_dim:
            raise ValueError(f"transformer.cond_dim ({t.cond_dim}) must equal lang_dim ({self.lang_dim})")
        if self.token_temperature <= 0:
            raise ValueError(f"token_temperature must be > 0, got {self.token_temperature}")
        self.cameras = tuple(self.cameras)
        self.unet_channels = tuple(self.unet_channels)

    # --- presets -------------------------------------------------------------------------
    @classmethod
    def paper(cls, **overrides) -> NSactorConfig:
        """Paper sizes: D = 100, C = 128, 256x256 map, VAR's tokenizer (ch 160, V 4096, Cvae 32, 10 scales),
        transformer depth 8, GNFactor's renderer."""
        base = cls(field=FeatureFieldConfig.paper(in_channels=128, d_feat=384))
        return replace(base, **overrides)

    @classmethod
    def cpu(cls, **overrides) -> NSactorConfig:
        """Small enough for a 2-core CPU: D = 32 (3.1 cm voxels), C = 16, 32x32 map with a 4-scale tokenizer."""
        vq = VQVAEConfig(vocab_size=256, z_channels=16, ch=16, ch_mult=(1, 2, 2), num_res_blocks=1,
                         patch_nums=(1, 2, 4, 8), image_size=32, norm_groups=8, using_sa=False, using_mid_sa=True)
        tr = NextScaleTransformerConfig(depth=2, width=64, num_heads=2, cond_dim=384, vocab_size=256, z_channels=16,
                                        patch_nums=(1, 2, 4, 8))
        fld = FeatureFieldConfig.cpu(in_channels=16, d_feat=384, rays_per_step=64, n_coarse=16, n_importance=4,
                                     n_depth_guided=4)
        base = cls(grid_size=32, feature_channels=16, unet_channels=(8, 16, 32, 64), map_size=32, vqvae=vq,
                   transformer=tr, heads_hidden=128, heads_trans_hidden=16, condenser_hidden=32, condenser_reduced=2,
                   field=fld)
        return replace(base, **overrides)

    @classmethod
    def preset(cls, name: str, **overrides) -> NSactorConfig:
        if name not in ("paper", "cpu"):
            raise ValueError(f"unknown preset {name!r}; expected 'paper' or 'cpu'")
        return getattr(cls, name)(**overrides)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["vqvae"] = asdict(self.vqvae)
        d["transformer"] = asdict(self.transformer)
        d["field"] = asdict(self.field)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NSactorConfig:
        d = dict(d)
        d["vqvae"] = VQVAEConfig(**_tuples(d["vqvae"]))
        d["transformer"] = NextScaleTransformerConfig(**_tuples(d["transformer"]))
        d["field"] = FeatureFieldConfig(**_tuples(d["field"]))
        return cls(**_tuples(d))

    # --- derived module configs ----------------------------------------------------------
    def unet_config(self) -> UNet3DConfig:
        return UNet3DConfig(in_channels=10, channels=self.unet_channels, out_channels=self.feature_channels)

    def heads_config(self) -> QHeadsConfig:
        return QHeadsConfig(in_channels=self.feature_channels, grid_size=self.grid_size, lang_dim=self.lang_dim,
                            proprio_dim=4, num_rotation_bins=NUM_ROTATION_BINS, trans_hidden=self.heads_trans_hidden,
                            hidden=self.heads_hidden, pool=self.heads_pool, fusion_depth=self.fusion_depth,
                            fusion_width=self.fusion_width, fusion_patch=self.fusion_patch)

    def condenser_config(self) -> CondenserConfig:
        groups = 8 if self.condenser_hidden % 8 == 0 else 1
        return CondenserConfig(in_channels=self.feature_channels, grid_size=self.grid_size, map_size=self.map_size,
                               out_channels=3, reduced_channels=self.condenser_reduced,
                               hidden_channels=self.condenser_hidden, norm_groups=groups)

    def field_config(self) -> FeatureFieldConfig:
        return replace(self.field, in_channels=self.feature_channels, d_feat=self.feat_dim, bounds=tuple(self.bounds))


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


# ======================================================================================
# Inputs
# ======================================================================================
def depth_to_world_points(depth_BHW: torch.Tensor, K_B33: torch.Tensor, E_B44: torch.Tensor) -> torch.Tensor:
    """Back-project depth (pixel centres, OpenCV camera) to world points ``[B, H*W, 3]``."""
    B, H, W = depth_BHW.shape
    dev = depth_BHW.device
    v, u = torch.meshgrid(torch.arange(H, device=dev) + 0.5, torch.arange(W, device=dev) + 0.5, indexing="ij")
    d = depth_BHW.float()
    fx, fy = K_B33[:, 0, 0, None, None], K_B33[:, 1, 1, None, None]
    cx, cy = K_B33[:, 0, 2, None, None], K_B33[:, 1, 2, None, None]
    cam = torch.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], dim=-1).reshape(B, -1, 3)
    return cam @ E_B44[:, :3, :3].transpose(1, 2) + E_B44[:, None, :3, 3]


class PrepareInputs(TensorDictModuleBase):
    """Observation -> ``voxels`` and ``lang_embedding`` (reads whichever of instruction/embedding is present)."""

    def __init__(self, cfg: NSactorConfig, language_encoder=None):
        super().__init__()
        self.cfg = cfg
        self.voxelizer = Voxelizer(VoxelizerConfig(grid_size=cfg.grid_size, bounds=tuple(cfg.bounds)))
        self.language_encoder = language_encoder
        cam_keys = [(K.CAMERAS, c, f) for c in cfg.cameras for f in (K.RGB, K.DEPTH, K.INTRINSICS, K.EXTRINSICS)]
        self.in_keys = cam_keys + [K.PROPRIO]
        self.out_keys = [A.VOXELS, A.LANG_EMBEDDING]

    def voxelize(self, td: TensorDictBase) -> torch.Tensor:
        pts, cols = [], []
        for c in self.cfg.cameras:
            cam = td[K.CAMERAS, c]
            pts.append(depth_to_world_points(cam[K.DEPTH], cam[K.INTRINSICS].float(), cam[K.EXTRINSICS].float()))
            cols.append(cam[K.RGB].reshape(cam[K.RGB].shape[0], -1, 3).float() / 255.0)
        return self.voxelizer(torch.cat(pts, 1), torch.cat(cols, 1))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set(A.VOXELS, self.voxelize(td))
        if A.LANG_EMBEDDING not in td.keys():
            if self.language_encoder is None:
                raise ValueError("no lang_embedding in the input and no language encoder to compute it")
            text = td.get(K.INSTRUCTION)
            texts = text.tolist() if hasattr(text, "tolist") else list(text)
            texts = [texts] if isinstance(texts, str) else texts
            emb = self.language_encoder.encode(texts).float()
            td.set(A.LANG_EMBEDDING, emb.to(td.device) if td.device is not None else emb)
        return td


# ======================================================================================
# Network
# ======================================================================================
class NSactorNet(nn.Module):
    """Tensor-in, tensor-out NSactor network (see the module docstring for the data flow)."""

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = UNet3D(cfg.unet_config())
        self.heads = QHeads(cfg.heads_config())
        if cfg.predictor == "var":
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
        if self.cfg.predictor == "var":
            self.tokenizer.eval()  # frozen: GroupNorm/dropout in eval mode, no EMA updates
        return self

    def condensed_map(self, v: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
        bev = birds_eye_view(voxels, self.cfg.map_size)
        return (bev + self.condenser(v)).clamp(-1.0, 1.0)

    def next_scale_refine(self, v, voxels, lang, cached: bool = False):
        """``v -> (v_ns, token logits [B, L, V], token targets [B, L])``."""
        q = self.tokenizer.quantize
        f = self.tokenizer.encode_features(self.condensed_map(v, voxels))
        teacher = q.encode_teacher_input(f)
        if cached:  # inference: scale-by-scale with the KV cache (no mask), same inputs as teacher forcing
            inputs = q.split_scales(teacher.x_BLCv_wo_first_l, include_first=False)
            logits = torch.cat(self.transformer.forward_cached(lang, inputs), dim=1)
        else:
            logits = self.transformer(lang, teacher.x_BLCv_wo_first_l)
        probs = F.softmax(logits.float() / self.cfg.token_temperature, dim=-1)
        probs_per_scale = q.split_scales(probs)
        f_hat = q.soft_teacher_input_and_fhat(probs_per_scale).f_hat_BChw
        decoded = self.tokenizer.fhat_to_images(f_hat, clamp=False)
        v_ns = self.expander(decoded)
        targets = torch.cat([i.reshape(i.shape[0], -1) for i in teacher.indices], dim=1)
        return v_ns, logits, targets

    def forward(self, voxels: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor, cached: bool = False,
                target_index: torch.Tensor | None = None):
        v = self.encoder(voxels)
        if self.cfg.predictor == "var":
            v_ns, logits, targets = self.next_scale_refine(v, voxels, lang, cached=cached)
            action_field = v + v_ns
        else:
            logits = targets = None
            action_field = v
        q_trans, q_rot, q_open, q_collide = self.heads(action_field, lang, proprio, target_index)
        outs = (q_trans, q_rot, q_open, q_collide, v)
        return outs + ((logits, targets) if logits is not None else ())


# ======================================================================================
# Actor
# ======================================================================================
class GreedyAction(TensorDictModuleBase):
    """Argmax of each Q-function -> a keyframe action for the env (paper eq. (5))."""

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        self.in_keys = [A.Q_TRANS, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE]
        self.out_keys = [(K.ACTION, f) for f in K.ACTION_FIELDS]
        b = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("_lo", b[:3], persistent=False)
        self.register_buffer("_size", (b[3:] - b[:3]) / cfg.grid_size, persistent=False)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        q_trans = td.get(A.Q_TRANS)
        B, D = q_trans.shape[0], q_trans.shape[-1]
        flat = q_trans.reshape(B, -1).argmax(-1)
        idx = torch.stack([flat // (D * D), (flat // D) % D, flat % D], dim=-1)
        pos = self._lo + (idx.float() + 0.5) * self._size
        bins = td.get(A.Q_ROT).argmax(-1)
        quat = torch.from_numpy(discrete_euler_to_quat(bins.cpu().numpy(), ROTATION_RESOLUTION_DEG)).float()
        td.set((K.ACTION, K.POSITION), pos)
        td.set((K.ACTION, K.QUATERNION), quat.to(pos.device))
        td.set((K.ACTION, K.GRIPPER_OPEN), td.get(A.Q_OPEN).argmax(-1, keepdim=True))
        td.set((K.ACTION, K.IGNORE_COLLISIONS), td.get(A.Q_COLLIDE).argmax(-1, keepdim=True))
        return td


class NSactorActor(TensorDictSequential):
    """``PrepareInputs -> NSactorNet -> GreedyAction`` as one TorchRL policy (works on unbatched env data).

    ``record_visuals=True`` keeps ``voxels`` and ``q_trans`` in the output (for rerun logging); otherwise the
    large intermediate tensors are dropped from what the policy returns to the env/collector.
    """

    def __init__(self, cfg: NSactorConfig, language_encoder=None, record_visuals: bool = False,
                 cached_inference: bool = True):
        self.cfg = cfg
        net = NSactorNet(cfg)
        outs = [A.Q_TRANS, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE, VOLUME]
        if cfg.predictor == "var":
            outs += [A.TOKEN_LOGITS, A.TOKEN_TARGETS]
        super().__init__(
            PrepareInputs(cfg, language_encoder),
            TensorDictModule(net, in_keys=[A.VOXELS, A.LANG_EMBEDDING, K.PROPRIO], out_keys=outs),
            GreedyAction(cfg),
        )
        self.record_visuals = record_visuals
        self.cached_inference = cached_inference

    @property
    def net(self) -> NSactorNet:
        return self.module[1].module

    @property
    def prepare(self) -> PrepareInputs:
        return self.module[0]

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if not self.training and self.cached_inference and self.cfg.predictor == "var":
            self.prepare(td)
            outs = self.net(td.get(A.VOXELS), td.get(A.LANG_EMBEDDING), td.get(K.PROPRIO), cached=True)
            for k, v in zip(self.module[1].out_keys, outs, strict=True):
                td.set(k, v)
            self.module[2](td)
        else:
            td = super().forward(td, *args, **kwargs)
        if not self.training:
            drop = [VOLUME, A.TOKEN_LOGITS, A.TOKEN_TARGETS, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE, A.LANG_EMBEDDING]
            if not self.record_visuals:
                drop += [A.VOXELS, A.Q_TRANS]
            td = td.exclude(*drop)
        if unbatched:
            td = td.squeeze(0)
            tensordict.update(td)
            return tensordict
        return td


# ======================================================================================
# Loss
# ======================================================================================
def translation_index(position_B3: torch.Tensor, bounds, grid_size: int) -> torch.Tensor:
    """PerAct voxel label: flat index of the voxel containing each position (``[B]``, clipped into the grid)."""
    b = torch.as_tensor(bounds, dtype=torch.float32, device=position_B3.device)
    size = (b[3:] - b[:3]) / grid_size
    idx = torch.floor((position_B3.float() - b[:3]) / (size + 1e-12)).long().clamp(0, grid_size - 1)
    return (idx[:, 0] * grid_size + idx[:, 1]) * grid_size + idx[:, 2]


def soft_cross_entropy(logits_BN: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy against class indices ``[B]`` or a target distribution ``[B, N]``."""
    if target.ndim == 1:
        return F.cross_entropy(logits_BN, target)
    return -(target * F.log_softmax(logits_BN.float(), dim=-1)).sum(-1).mean()


class NSactorLoss(LossModule):
    """Behaviour cloning (eq. (6)) + weighted reconstruction (eq. (3), (7)) + auxiliary VAR token loss.

    Reads: the actor's inputs (cameras, proprio, ``lang_embedding``), the labels ``("action", position /
    rot_bins / gripper_open / ignore_collisions)``, and for the reconstruction ``("nerf", rgb / depth /
    intrinsics / extrinsics / semantic)`` with ``nerf_valid``. Writes ``loss_trans``, ``loss_rot``,
    ``loss_open``, ``loss_collide``, ``loss_recon``, ``loss_token`` and accuracy diagnostics.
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

    def _recon(self, td: TensorDictBase, generator=None) -> tuple[torch.Tensor, dict]:
        """GNFactor rendering loss on rays from the extra views of the rows that have them."""
        zero = torch.zeros((), device=td.get(VOLUME).device)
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
        out = self.field.render(td.get(VOLUME)[valid].float(), o, d, generator=generator)
        return self.field.reconstruction_loss(out, target_rgb, target_feat)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        D = self.cfg.grid_size
        k = self._keys
        # labels first: the loss runs the network only (not GreedyAction, which would write the action keys)
        trans_label = translation_index(tensordict.get(k.position), self.cfg.bounds, D)
        rot_label = tensordict.get(k.rot_bins).long()
        open_label = tensordict.get(k.gripper_open).reshape(-1).long()
        collide_label = tensordict.get(k.ignore_collisions).reshape(-1).long()
        td = self.actor.prepare(tensordict.copy())
        module = self.actor.module[1]
        # teacher forcing of the local rotation features: read them at the label's voxel (pool="max_local")
        target = trans_label if self.cfg.heads_pool == "max_local" else None
        outs = module.module(td.get(A.VOXELS), td.get(A.LANG_EMBEDDING), td.get(K.PROPRIO), target_index=target)
        for key, value in zip(module.out_keys, outs, strict=True):
            td.set(key, value)
        B = td.batch_size[0]
        q_trans = td.get(A.Q_TRANS).reshape(B, -1)
        q_rot = td.get(A.Q_ROT)
        q_open, q_collide = td.get(A.Q_OPEN), td.get(A.Q_COLLIDE)
        losses = {
            A.LOSS_TRANS: soft_cross_entropy(q_trans, self._trans_target(trans_label)),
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
            pred = q_trans.argmax(-1)
            pidx = torch.stack([pred // (D * D), (pred // D) % D, pred % D], -1)
            lidx = torch.stack([trans_label // (D * D), (trans_label // D) % D, trans_label % D], -1)
            rot_err = (q_rot.argmax(-1) - rot_label).abs()
            rot_err = torch.minimum(rot_err, q_rot.shape[-1] - rot_err)
            diag = {
                "acc_trans": (pred == trans_label).float().mean(),
                "acc_trans_1": ((pidx - lidx).abs().amax(-1) <= 1).float().mean(),  # within one voxel
                "acc_rot_1": (rot_err <= 1).all(-1).float().mean(),  # every axis within one bin (5 deg)
                "acc_rot": (q_rot.argmax(-1) == rot_label).all(-1).float().mean(),
                "acc_open": (q_open.argmax(-1) == open_label).float().mean(),
                "acc_collide": (q_collide.argmax(-1) == collide_label).float().mean(),
            }
            diag |= {f"recon_{n}": v for n, v in parts.items()}
        return TensorDict({**losses, **diag}, batch_size=[])

    def _trans_target(self, label_B: torch.Tensor) -> torch.Tensor:
        """One-hot (sigma 0) or Gaussian-smoothed distribution over the D^3 voxels around the label voxel."""
        D, sigma = self.cfg.grid_size, self.cfg.trans_label_sigma
        if sigma <= 0:
            return label_B
        idx = torch.stack([label_B // (D * D), (label_B // D) % D, label_B % D], -1).float()  # [B, 3]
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


# ======================================================================================
# Factories
# ======================================================================================
def make_actor(cfg: NSactorConfig, language_encoder=None, **kw) -> NSactorActor:
    return NSactorActor(cfg, language_encoder, **kw)


def make_loss(actor: NSactorActor, feature_teacher=None, **kw) -> NSactorLoss:
    return NSactorLoss(actor, feature_teacher, **kw)


def trainable_parameters(module: nn.Module):
    return [p for p in module.parameters() if p.requires_grad]


def make_optimizer(loss: NSactorLoss, lr: float = 5e-4, weight_decay: float = 1e-6, betas=(0.9, 0.999)):
    """LAMB (You et al.) from timm, PerAct/GNFactor's optimizer and settings (lr 5e-4, weight decay 1e-6)."""
    from timm.optim import Lamb

    return Lamb(trainable_parameters(loss), lr=lr, weight_decay=weight_decay, betas=betas)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return int(sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only))


def lang_table(instructions: list[str], encoder) -> torch.Tensor:
    """Embeddings of a dataset's instruction vocabulary, so batches look them up by ``instruction_id``."""
    return encoder.encode(list(instructions)).float()


def attach_language(batch: TensorDictBase, table: torch.Tensor) -> TensorDictBase:
    batch.set(A.LANG_EMBEDDING, table[batch.get(INSTRUCTION_ID).reshape(-1).long()])
    return batch


__all__ = [
    "NSactorConfig", "NSactorNet", "NSactorActor", "NSactorLoss", "PrepareInputs", "GreedyAction",
    "make_actor", "make_loss", "make_optimizer", "count_parameters", "translation_index", "lang_table",
    "attach_language", "depth_to_world_points", "VOLUME",
]
