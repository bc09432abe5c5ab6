"""NSactor as a TorchRL actor and loss.

Data flow (paper Fig. 2; ``D`` voxels per side, ``C`` feature channels; the ``cpu`` preset adds a fine level):

1. :class:`PrepareInputs` — policy cameras (RGB-D, intrinsics, extrinsics) -> world point cloud ``point_cloud
   [B, N, 3]`` and ``point_colors [B, N, 3]``; instruction string -> sentence embedding ``lang_embedding [B, L]``
   (cached per string) unless the input already carries it.
2. :class:`NSactorNet` — a condition ``cond = MLP(lang, proprio)`` FiLM-conditions every level of the encoders.
   Coarse level: the point cloud voxelized in the scene bounds, ``v = UNet3D(voxels, cond)`` ``[B, C, D, D, D]``.
   With ``predictor="var"`` the condenser maps ``v`` to ``map [B, 3, M, M]`` (a bird's-eye projection of the voxel
   colours plus a learned residual), the frozen multi-scale VQVAE encodes it to token maps ``r_1..r_K`` (the
   targets of the auxiliary VAR loss) and the teacher-forcing input, the next-scale transformer (language token =
   start token and AdaLN condition) predicts the logits of every scale, their softmax gives *soft* code embeddings
   accumulated into ``f_hat`` by the quantizer, the VQVAE decoder maps ``f_hat`` back to a map and the expander
   lifts it to ``v_ns``; the neural action field is ``v + v_ns``. With ``predictor="none"`` (the GNFactor-like
   ablation) it is ``v``. ``q_trans [B, D, D, D]`` comes from it.
   Fine level (``fine.grid_size > 0``, C2F-ARM's coarse-to-fine cascade): a cube of half-size ``fine.half_size``
   around the chosen coarse voxel (the label's coarse voxel, jittered, in training; the argmax at inference) is
   re-voxelized at ``fine.grid_size^3`` and encoded by a second FiLM-conditioned UNet (its condition also carries
   the coarse field's global features), giving ``q_trans_fine [B, d, d, d]`` and ``fine_box [B, 6]``.
   Rotation / gripper / collision Q (``q_rot [B, 3, 72]``, ``q_open [B, 2]``, ``q_collide [B, 2]``) are read from
   the last level's features at its chosen voxel plus pooled features of every level.
3. :class:`GreedyAction` — argmax of each Q back to a keyframe action (voxel centre of the last level, PerAct bins
   -> quaternion).

Why soft tokens: the paper decodes "the discrete token map at the final scale"; a hard argmax has no gradient,
so the behaviour-cloning loss would never reach the transformer. We decode the expected embedding
``softmax(logits / tau) @ codebook`` of every scale instead (``tau = token_temperature``); the VAR
cross-entropy on the observation's own tokens (``loss_token``) keeps the logits a calibrated token predictor.
Because every scale's input comes from the observation (teacher forcing with the observation's tokens at train
*and* test time, the KV-cached path at inference), the observation drives the prediction. See ``docs/design.md``.

:class:`NSactorLoss` (TorchRL ``LossModule``) runs the actor's own Q-network (with the label position as the
teacher-forcing input) and returns ``loss_trans`` (cross-entropy of every translation level), ``loss_rot``,
``loss_open``, ``loss_collide`` (paper eq. (6)), ``loss_recon`` (eq. (3) times ``lambda_recon``, GNFactor
rendering of RGB and teacher features on rays from the extra views) and ``loss_token`` (auxiliary VAR CE).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn.functional as F
from nsactor.envs import keys as K
from nsactor.envs.geometry import discrete_euler_to_quat, quat_to_discrete_euler
from nsactor.envs.keys import NERF_VALID, ROT_BINS
from nsactor.modules.condenser import CondenserConfig, DimensionCondenser, DimensionExpander, birds_eye_view
from nsactor.modules.conventions import NUM_ROTATION_BINS, ROTATION_RESOLUTION_DEG, SCENE_BOUNDS
from nsactor.modules.feature_field import FeatureField, FeatureFieldConfig, gather_pixels, sample_rays
from nsactor.modules.language import VocabularyWhitening, VocabularyWhiteningConfig
from nsactor.modules.next_scale_transformer import NextScaleTransformer, NextScaleTransformerConfig
from nsactor.modules.proprio import ProprioEncoding, ProprioEncodingConfig
from nsactor.modules.q_heads import (
    TRANSLATION_DECODES,
    QHeads,
    QHeadsConfig,
    decode_translation,
    flat_to_index,
    global_max_pool,
    index_to_flat,
)
from nsactor.modules.unet3d import UNet3D, UNet3DConfig
from nsactor.modules.voxelizer import NUM_VOXEL_CHANNELS, Voxelizer, VoxelizerConfig
from nsactor.modules.vqvae import MultiScaleVQVAE, VQVAEConfig
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.objectives import LossModule

from . import keys as A

VOLUME = "volume"  # [B, C, D, D, D] coarse encoder output v (read by the reconstruction loss)
VOLUME_NS = "volume_ns"  # [B, C, D, D, D] the next-scale branch's refinement v_ns (predictor="var"; diagnostics)
VOLUME_BASE = "volume_base"  # [B, C, D, D, D] the volume v_ns is added to (v, or the fine level's; diagnostics)
PREDICTORS = ("var", "none")
BRANCH_LEVELS = ("coarse", "fine")
TOKEN_MODES = ("soft", "hard")
COARSE_ENTRIES = ("conv", "pointwise")
LANG_NORMS = ("none", "whiten")
LOSS_KEYS = (A.LOSS_TRANS, A.LOSS_ROT, A.LOSS_OPEN, A.LOSS_COLLIDE, A.LOSS_RECON, A.LOSS_TOKEN)
# Version of the model's parameter layout and config schema inside checkpoints; bump when either changes.
MODEL_SCHEMA_VERSION = 3


# ======================================================================================
# Config
# ======================================================================================
@dataclass
class FineLevelConfig:
    """The fine level of the coarse-to-fine translation cascade (C2F-ARM, ``voxel_sizes: [16, 16]``).

    Args:
        grid_size: voxels per side of the fine cube (0: no fine level, a single translation grid as in the paper).
        half_size: half side of the fine cube, metres (C2F-ARM ``bounds_offset`` 0.15). It must hold the target when
            the coarse choice is one voxel off, and enough of the scene around it to localize an approach pose in
            free space (measured: with 0.08 m the fine level did not fit its training keyframes, see
            ``docs/experiments.md``).
        jitter: training only: the cube is centred on the label's coarse voxel plus a uniform offset of up to this
            many metres per axis, so the fine level sees its target off-centre as it will when the coarse argmax is
            off (teacher forcing alone would teach it that the target sits at the centre).
        context: the fine level's FiLM condition also gets the coarse field's global max-pooled features.
        coarse_features: the fine encoder's input also gets, at every fine voxel, the coarse field's features and
            coarse translation Q of the coarse voxel containing it (``C + 1`` channels, gathered, so their gradient
            is a cheap scatter-add): the fine level starts from what the coarse level found instead of localizing
            the target again from raw voxels.
        coarse_entry: how the fine encoder's first layer reads those coarse channels: ``"conv"`` (its 3x3x3
            convolution over voxels and coarse channels together) or ``"pointwise"`` (a 1x1x1 map of the coarse
            channels added to the 3x3x3 convolution of the voxels: the coarse values are constant over the ~3 fine
            voxels of each coarse voxel, and the 3x3x3 kernel over 17 channels was a quarter of the step's arithmetic).
    """

    grid_size: int = 0
    half_size: float = 0.16
    jitter: float = 0.04
    context: bool = True
    coarse_features: bool = True
    coarse_entry: str = "conv"

    def __post_init__(self):
        if not isinstance(self.grid_size, int) or self.grid_size < 0 or self.grid_size == 1:
            raise ValueError(f"fine.grid_size must be 0 (off) or an int >= 2, got {self.grid_size!r}")
        if self.grid_size and not self.half_size > 0:
            raise ValueError(f"fine.half_size must be > 0 metres, got {self.half_size!r}")
        if self.jitter < 0:
            raise ValueError(f"fine.jitter must be >= 0 metres, got {self.jitter!r}")
        if self.coarse_entry not in COARSE_ENTRIES:
            raise ValueError(f"fine.coarse_entry must be one of {COARSE_ENTRIES}, got {self.coarse_entry!r}")


@dataclass
class NSactorConfig:
    """Every size of the model in one place; the module configs are derived from it (a preset is just values).

    Args:
        grid_size: voxels per side ``D`` of the coarse (or only) translation level (paper / PerAct 100).
        feature_channels: channels ``C`` of the volumes (paper / GNFactor 128).
        unet_channels: the UNets' per-level widths (GNFactor 8/16/32/64).
        voxel_features: ``"peract"`` (xyz in metres, rgb [0, 1], occupancy, index) or ``"local"`` (position inside
            the voxel, rgb [-1, 1], occupancy, index): see :mod:`nsactor.modules.voxelizer`.
        voxel_colour: how a voxel's colour pools its points, ``"mean"`` (PerAct) or ``"saturation"`` (saturated
            points weigh more, so a small coloured part tints its voxel): :class:`~nsactor.modules.voxelizer.
            VoxelizerConfig`'s ``colour``; both levels and the bird's-eye map read the result.
        cond_dim: size of the FiLM condition ``MLP(lang, proprio)`` fed to every encoder level (0: unconditioned
            encoders; the heads still see language and proprio).
        fine: the fine translation level (:class:`FineLevelConfig`; ``grid_size=0`` for a single level).
        map_size: side of the condensed 2D map ``M`` (paper 256).
        predictor: ``"var"`` (NSactor) or ``"none"`` (the GNFactor-like ablation, no condenser/VQVAE/transformer).
        branch_level: the volume the next-scale branch refines: ``"coarse"`` (the paper's: the scene volume ``v``)
            or ``"fine"`` (the fine cube's, the level that limits translation precision; needs a fine level whose
            grid equals the coarse one, so that the condenser, tokenizer and expander keep their sizes). The
            tokenizer is then pretrained on bird's-eye maps of the fine cubes.
        vqvae: tokenizer config (its image size must equal ``map_size``).
        transformer: next-scale transformer config (vocabulary / latent channels / scales follow ``vqvae``).
        heads: Q-head config; its ``in_channels``, ``grid_sizes`` and ``lang_dim`` follow this config.
        lang_dim: sentence-embedding size (MiniLM 384; CLIP 512/768).
        lang_norm: what the network does to the sentence embedding before any layer reads it: ``"none"`` (the raw
            embedding) or ``"whiten"`` (:class:`~nsactor.modules.language.VocabularyWhitening`, fitted on the training
            dataset's distinct instructions when the agent is built: every direction in which they differ at
            comparable scale, so a variation's word is not drowned by the task's sentence).
        lang_whiten_shrink: the whitening's ``eps / mean(eigenvalue)`` (0: full whitening).
        time_octaves: Fourier features of the proprio's time input appended before any layer reads it
            (:class:`~nsactor.modules.proprio.ProprioEncoding`; 0: off, PerAct's raw time only): the step of the task
            as a code the FiLM condition and the heads can tell apart between consecutive keyframes.
        feat_dim: size of the 2D feature teacher's embedding regressed by the field.
        field: feature-field settings other than the sizes above.
        token_temperature: softmax temperature of the soft token embeddings.
        kv_cache: inference runs the transformer scale by scale with its KV cache (VAR's way) or, if False, in one
            block-causally masked pass; the outputs are equal (tested). At the ``cpu`` preset's 85 tokens the one
            pass is faster on a CPU (35.6 against 39.8 ms per batch-1 inference, measured; many small calls cost
            more than the attention they save); at the paper's 680 tokens the cache saves work.
        token_mode: ``"soft"`` (the expected code embedding under the softmax) or ``"hard"`` (the argmax code, as VAR
            decodes at inference, with a straight-through gradient into the softmax).
        lambda_token: weight of the auxiliary VAR cross-entropy.
        translation_decode: how the policy reads a position from the last translation level's Q volume:
            ``"argmax"`` (the best voxel's centre, PerAct; the default, so checkpoints saved before the field existed
            decode as they were evaluated) or ``"local_mean"`` (the softmax-weighted mean of the voxel centres of the
            3x3x3 window around it: sub-voxel positions; a decoding choice only, training is unchanged).
        trans_label_sigma, rot_label_sigma: standard deviation (voxels / bins) of Gaussian-smoothed targets for the
            translation and rotation cross-entropies (RVT-style heatmap targets); 0 keeps PerAct's one-hot targets.
        cameras: policy cameras fused into the point cloud (GNFactor/NSactor: front only).
        bounds: scene bounds (PerAct).
    """

    grid_size: int = 100
    feature_channels: int = 128
    unet_channels: tuple[int, int, int, int] = (8, 16, 32, 64)
    voxel_features: str = "peract"
    voxel_colour: str = "mean"
    cond_dim: int = 128
    fine: FineLevelConfig = field(default_factory=FineLevelConfig)
    map_size: int = 256
    predictor: str = "var"
    branch_level: str = "coarse"
    vqvae: VQVAEConfig = field(default_factory=VQVAEConfig)
    transformer: NextScaleTransformerConfig = field(default_factory=NextScaleTransformerConfig.paper)
    heads: QHeadsConfig = field(default_factory=lambda: QHeadsConfig(hidden=256, trans_hidden=64, pool="max"))
    lang_dim: int = 384
    lang_norm: str = "none"
    lang_whiten_shrink: float = 0.1
    time_octaves: int = 0
    feat_dim: int = 384
    condenser_hidden: int = 64
    condenser_reduced: int = 8
    field: FeatureFieldConfig = field(default_factory=FeatureFieldConfig.paper)
    token_temperature: float = 1.0
    token_mode: str = "soft"
    kv_cache: bool = True
    lambda_token: float = 0.1
    trans_label_sigma: float = 0.0  # voxels; 0 = PerAct's one-hot translation target
    translation_decode: str = "argmax"
    rot_label_sigma: float = 0.0  # bins; 0 = one-hot rotation targets
    cameras: tuple[str, ...] = ("front",)
    bounds: tuple[float, ...] = SCENE_BOUNDS

    def __post_init__(self):
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, got {self.predictor!r}")
        if self.branch_level not in BRANCH_LEVELS:
            raise ValueError(f"branch_level must be one of {BRANCH_LEVELS}, got {self.branch_level!r}")
        if self.predictor == "var" and self.branch_level == "fine" and self.fine.grid_size != self.grid_size:
            raise ValueError(f"branch_level='fine' needs fine.grid_size equal to grid_size ({self.grid_size}), got "
                             f"{self.fine.grid_size} (0: no fine level)")
        if self.predictor == "var" and self.vqvae.image_size != self.map_size:
            raise ValueError(f"vqvae.image_size ({self.vqvae.image_size}) must equal map_size ({self.map_size})")
        t, q = self.transformer, self.vqvae
        if self.predictor == "var" and (t.vocab_size != q.vocab_size or t.z_channels != q.z_channels
                                        or tuple(t.patch_nums) != tuple(q.patch_nums)):
            raise ValueError("transformer vocab_size / z_channels / patch_nums must match the vqvae's")
        if t.cond_dim != self.lang_dim:
            raise ValueError(f"transformer.cond_dim ({t.cond_dim}) must equal lang_dim ({self.lang_dim})")
        if self.token_mode not in TOKEN_MODES:
            raise ValueError(f"token_mode must be one of {TOKEN_MODES}, got {self.token_mode!r}")
        if self.translation_decode not in TRANSLATION_DECODES:
            raise ValueError(f"translation_decode must be one of {TRANSLATION_DECODES}, "
                             f"got {self.translation_decode!r}")
        if self.lang_norm not in LANG_NORMS:
            raise ValueError(f"lang_norm must be one of {LANG_NORMS}, got {self.lang_norm!r}")
        self.lang_whitening_config()  # validates lang_whiten_shrink also while the whitening is off
        proprio = self.proprio_config()  # validates time_octaves
        if self.token_temperature <= 0:
            raise ValueError(f"token_temperature must be > 0, got {self.token_temperature}")
        if not isinstance(self.cond_dim, int) or self.cond_dim < 0:
            raise ValueError(f"cond_dim must be an int >= 0, got {self.cond_dim!r}")
        self.cameras = tuple(self.cameras)
        self.unet_channels = tuple(self.unet_channels)
        self.bounds = tuple(self.bounds)
        levels = (self.grid_size,) + ((self.fine.grid_size,) if self.fine.grid_size else ())
        # the heads' sizes are the model's, whatever a config file says
        self.heads = replace(self.heads, in_channels=self.feature_channels, grid_sizes=levels, lang_dim=self.lang_dim,
                             proprio_dim=proprio.out_dim)
        self.voxelizer_config()  # validates voxel_features and voxel_colour

    @property
    def levels(self) -> tuple[int, ...]:
        """Voxels per side of every translation level, coarse first."""
        return self.heads.grid_sizes

    # --- presets -------------------------------------------------------------------------
    @classmethod
    def paper(cls, **overrides) -> NSactorConfig:
        """Paper sizes: D = 100, C = 128, 256x256 map, VAR's tokenizer (ch 160, V 4096, Cvae 32, 10 scales),
        transformer depth 8, GNFactor's renderer, one translation level, max-pooled heads."""
        base = cls(field=FeatureFieldConfig.paper(in_channels=128, d_feat=384))
        return replace(base, **overrides)

    @classmethod
    def cpu(cls, **overrides) -> NSactorConfig:
        """Sized for a 2-core CPU (``docs/experiments.md`` measures every choice): a coarse-to-fine translation
        cascade of two 16^3 levels (6.25 cm coarse voxels; a 0.32 m fine cube of 2 cm voxels around the coarse
        choice), C = 16, FiLM-conditioned encoders, heads reading the fine features at the chosen voxel, both levels
        average-pooled to 4^3 cells and the gripper's current rotation, the time input's 4-octave code, a 16x16
        condensed map with a 4-scale tokenizer (85 tokens), and the rendering loss off (``field.lambda_recon = 0``)."""
        # the bird's-eye map has the coarse grid's 16x16 cells (a 32x32 map cost 34 ms more per step, measured)
        vq = VQVAEConfig(vocab_size=256, z_channels=16, ch=16, ch_mult=(1, 2), num_res_blocks=1,
                         patch_nums=(1, 2, 4, 8), image_size=16, norm_groups=8, using_sa=False, using_mid_sa=True)
        tr = NextScaleTransformerConfig(depth=2, width=64, num_heads=2, cond_dim=384, vocab_size=256, z_channels=16,
                                        patch_nums=(1, 2, 4, 8))
        # 32 rays per item: the rendering loss cost 50 ms per step with 64, 14 ms with 32 (measured)
        # lambda_recon 0: at this budget the rendering loss cost steps and success (37/27% vs 50/40% on three
        # tasks in 10 min, docs/experiments.md M1, N1); the field stays built and
        # `+model.overrides.field.lambda_recon=0.01` (GNFactor's weight) turns it back on
        fld = FeatureFieldConfig.cpu(in_channels=16, d_feat=384, rays_per_step=32, n_coarse=16, n_importance=4,
                                     n_depth_guided=4, lambda_recon=0.0)
        base = cls(grid_size=16, feature_channels=16, unet_channels=(8, 16, 32, 64), voxel_features="local",
                   cond_dim=128, fine=FineLevelConfig(grid_size=16, half_size=0.16, jitter=0.04), map_size=16,
                   vqvae=vq, transformer=tr,
                   # spatial_pool=4: where things lie (the targets around slide's block, the shelf) reaches the
                   # rotation heads; the ten-task default 30.4% (one training seed) against 22.5 +- 1.3% (three)
                   # without it (docs/experiments.md D5)
                   heads=QHeadsConfig(hidden=256, trans_hidden=16, pool="local", spatial_pool=4,
                                      current_rotation=True),
                   condenser_hidden=32, condenser_reduced=2, field=fld, kv_cache=False,
                   # time_octaves=4: the step of the task as a code (modules/proprio.py); a policy without it
                   # predicted up to 30% of a task's own training keyframes at another step's target, and the ten-task
                   # default rose from 29.0 +- 2.0% to 38.6 +- 0.8% (two seeds each; docs/experiments.md section 10)
                   time_octaves=4)
        return replace(base, **overrides)

    @classmethod
    def preset(cls, name: str, **overrides) -> NSactorConfig:
        if name not in ("paper", "cpu"):
            raise ValueError(f"unknown preset {name!r}; expected 'paper' or 'cpu'")
        return getattr(cls, name)(**overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NSactorConfig:
        d = dict(d)
        nested = {"vqvae": VQVAEConfig, "transformer": NextScaleTransformerConfig, "field": FeatureFieldConfig,
                  "heads": QHeadsConfig, "fine": FineLevelConfig}
        for key, klass in nested.items():
            if key in d:
                d[key] = klass(**_tuples(d[key]))
        return cls(**_tuples(d))

    # --- derived module configs ----------------------------------------------------------
    def voxelizer_config(self, level: int = 0) -> VoxelizerConfig:
        return VoxelizerConfig(grid_size=self.levels[level], bounds=self.bounds, features=self.voxel_features,
                               colour=self.voxel_colour)

    def lang_whitening_config(self) -> VocabularyWhiteningConfig:
        return VocabularyWhiteningConfig(dim=self.lang_dim, shrink=float(self.lang_whiten_shrink))

    def proprio_config(self) -> ProprioEncodingConfig:
        # the env's low-dim state (PerAct: 4, time last); shapes of the raw input are checked by the encoding
        return ProprioEncodingConfig(dim=K.PROPRIO_DIM, time_index=K.PROPRIO_DIM - 1, time_octaves=self.time_octaves)

    def unet_config(self, in_channels: int = NUM_VOXEL_CHANNELS, extra_channels: int = 0) -> UNet3DConfig:
        """A level's encoder; ``extra_channels`` of ``in_channels`` are the coarse ones (the fine level), read as
        ``fine.coarse_entry`` says."""
        pointwise = self.fine.coarse_entry == "pointwise" and extra_channels > 0
        return UNet3DConfig(in_channels=in_channels, channels=self.unet_channels, out_channels=self.feature_channels,
                            cond_dim=self.cond_dim, extra_channels=extra_channels if pointwise else 0,
                            extra_kernel=1 if pointwise else 3)

    def fine_in_channels(self) -> int:
        return NUM_VOXEL_CHANNELS + (self.feature_channels + 1 if self.fine.coarse_features else 0)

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


def _texts(value) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, (NonTensorData, NonTensorStack)):
        value = value.tolist()
    return [value] if isinstance(value, str) else [str(v) for v in value]


class PrepareInputs(TensorDictModuleBase):
    """Observation -> ``point_cloud``, ``point_colors`` and ``lang_embedding``.

    The language embedding is taken from the input when present (e.g. precomputed per dataset instruction),
    otherwise computed from the ``instruction`` text with the language encoder (cached per string). A missing camera
    field, or neither an instruction nor an embedding, raises a ``KeyError`` naming the key.
    """

    def __init__(self, cfg: NSactorConfig, language_encoder=None):
        super().__init__()
        self.cfg = cfg
        self.language_encoder = language_encoder
        self.camera_keys = [(K.CAMERAS, c, f) for c in cfg.cameras for f in (K.RGB, K.DEPTH, K.INTRINSICS,
                                                                             K.EXTRINSICS)]
        self.current_rotation = cfg.heads.current_rotation
        self.in_keys = self.camera_keys + [K.PROPRIO] + ([K.EE_POSE] if self.current_rotation else [])
        self.out_keys = [A.POINT_CLOUD, A.POINT_COLORS, A.LANG_EMBEDDING] + (
            [A.CURRENT_ROT_BINS] if self.current_rotation else [])

    def point_cloud(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """World points ``[B, N, 3]`` and colours in [0, 1] ``[B, N, 3]`` of the policy cameras."""
        missing = [k for k in self.camera_keys if k not in td.keys(include_nested=True)]
        if missing:
            raise KeyError(f"NSactor needs the policy camera fields {missing} (cameras {list(self.cfg.cameras)}); "
                           f"the input has {sorted(map(str, td.keys(include_nested=True, leaves_only=True)))[:20]}")
        pts, cols = [], []
        for c in self.cfg.cameras:
            cam = td[K.CAMERAS, c]
            pts.append(depth_to_world_points(cam[K.DEPTH], cam[K.INTRINSICS].float(), cam[K.EXTRINSICS].float()))
            cols.append(cam[K.RGB].reshape(cam[K.RGB].shape[0], -1, 3).float() / 255.0)
        return torch.cat(pts, 1), torch.cat(cols, 1)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pts, cols = self.point_cloud(td)
        td.set(A.POINT_CLOUD, pts)
        td.set(A.POINT_COLORS, cols)
        if A.LANG_EMBEDDING not in td.keys():
            if K.INSTRUCTION not in td.keys():
                raise KeyError(f"NSactor needs the instruction text ({K.INSTRUCTION!r}) or its embedding "
                               f"({A.LANG_EMBEDDING!r}) in the input; neither is present (demo batches from "
                               f"load_demos carry {K.INSTRUCTION!r})")
            if self.language_encoder is None:
                raise ValueError(f"no {A.LANG_EMBEDDING!r} in the input and no language encoder to compute it")
            emb = self.language_encoder.encode(_texts(td.get(K.INSTRUCTION))).float()
            td.set(A.LANG_EMBEDDING, emb.to(pts.device))
        if K.PROPRIO not in td.keys():
            raise KeyError(f"NSactor needs {K.PROPRIO!r} (PerAct's low-dim state) in the input")
        if self.current_rotation:
            if K.EE_POSE not in td.keys():
                raise KeyError(f"NSactor (heads.current_rotation) needs the gripper pose {K.EE_POSE!r} in the input")
            quat = td.get(K.EE_POSE)[:, 3:].detach().cpu().double().numpy()
            td.set(A.CURRENT_ROT_BINS, torch.from_numpy(quat_to_discrete_euler(quat)).to(pts.device))
        return td


# ======================================================================================
# Network
# ======================================================================================
class NSactorNet(nn.Module):
    """Tensor-in, tensor-out NSactor network (see the module docstring for the data flow).

    ``forward(points, colors, lang, proprio, target_position=None)`` returns, in :meth:`output_keys` order, the coarse
    ``q_trans``, (with a fine level) ``q_trans_fine`` and ``fine_box``, ``q_rot``, ``q_open``, ``q_collide``, the
    coarse volume ``v``, the coarse ``voxels`` and (``predictor="var"``) the token logits and targets.
    ``target_position`` (training only) is the label position: it places the fine cube and the local read-out of
    the heads (teacher forcing); without it the argmax of each level decides.
    """

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        self.use_kv_cache = cfg.kv_cache  # inference with the KV cache (scale by scale), equal to teacher forcing
        if cfg.lang_norm == "whiten":
            self.lang_norm = VocabularyWhitening(cfg.lang_whitening_config())
        self.proprio_enc = ProprioEncoding(cfg.proprio_config())
        if cfg.cond_dim:
            self.cond = nn.Sequential(nn.Linear(cfg.lang_dim + self.proprio_enc.cfg.out_dim, cfg.cond_dim), nn.SiLU(),
                                      nn.Linear(cfg.cond_dim, cfg.cond_dim))
        self.voxelizer = Voxelizer(cfg.voxelizer_config(0))
        self.encoder = UNet3D(cfg.unet_config())
        if cfg.fine.grid_size:
            self.fine_voxelizer = Voxelizer(cfg.voxelizer_config(1))
            fine_in = cfg.fine_in_channels()  # the voxels' channels, then the coarse ones
            self.fine_encoder = UNet3D(cfg.unet_config(fine_in, fine_in - NUM_VOXEL_CHANNELS))
            if cfg.fine.context and cfg.cond_dim:
                self.fine_context = nn.Linear(cfg.feature_channels, cfg.cond_dim)
        self.heads = QHeads(cfg.heads)
        b = torch.tensor(cfg.bounds, dtype=torch.float32)
        self.register_buffer("_lo", b[:3], persistent=False)
        self.register_buffer("_hi", b[3:], persistent=False)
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

    def output_keys(self) -> list:
        keys = [A.Q_TRANS]
        if self.cfg.fine.grid_size:
            keys += [A.Q_TRANS_FINE, A.FINE_BOX]
        keys += [A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE, VOLUME, A.VOXELS]
        if self.cfg.predictor == "var":
            keys += [A.TOKEN_LOGITS, A.TOKEN_TARGETS, VOLUME_NS, VOLUME_BASE]
        return keys

    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.predictor == "var":
            self.tokenizer.eval()  # frozen: GroupNorm/dropout in eval mode, no EMA updates
        return self

    # --- the NSactor branch ----------------------------------------------------------------
    def condensed_map(self, v: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
        bev = birds_eye_view(voxels, self.cfg.map_size, features=self.cfg.voxel_features)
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
        if self.cfg.token_mode == "hard":  # the argmax code's embedding; gradient as if soft (straight-through)
            hard = F.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs)
            probs = hard + probs - probs.detach()
        f_hat = q.soft_fhat(probs)
        decoded = self.tokenizer.fhat_to_images(f_hat, clamp=False)
        v_ns = self.expander(decoded)
        targets = torch.cat([i.reshape(i.shape[0], -1) for i in teacher.indices], dim=1)
        return v_ns, logits, targets

    # --- the cascade ------------------------------------------------------------------------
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
        flat_BN = self.voxel_of(centres_BN3, torch.cat([self._lo, self._hi]).expand(B, 6), D)
        x_BNC = coarse_BCDDD.movedim(1, -1).reshape(B, -1, C)
        out = torch.gather(x_BNC, 1, flat_BN[..., None].expand(-1, -1, C))  # [B, d^3, C]
        # [B, d, d, d, C] in memory: channels_last_3d, what the encoder runs in
        return out.view(B, d, d, d, C).permute(0, 4, 1, 2, 3)

    @staticmethod
    def voxel_of(position_B3: torch.Tensor, box_B6: torch.Tensor, d: int) -> torch.Tensor:
        """Flat index ``[B, ...]`` of the voxel of each ``position [B, ..., 3]`` in a ``d^3`` grid over each item's box
        (clipped into it)."""
        box = box_B6.view(box_B6.shape[0], *([1] * (position_B3.ndim - 2)), 6)
        lo, hi = box[..., :3], box[..., 3:]
        idx = torch.floor((position_B3.float() - lo) / ((hi - lo) / d)).long().clamp(0, d - 1)
        return index_to_flat(idx, d)

    def language(self, lang: torch.Tensor) -> torch.Tensor:
        """The sentence embedding as the layers read it (``lang_norm``: raw or whitened)."""
        return self.lang_norm(lang) if self.cfg.lang_norm == "whiten" else lang

    def forward(self, points: torch.Tensor, colors: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor,
                target_position: torch.Tensor | None = None, current_rot_bins: torch.Tensor | None = None):
        cfg = self.cfg
        B = points.shape[0]
        lang = self.language(lang)  # every reader of the instruction (FiLM condition, heads, transformer) sees it
        proprio = self.proprio_enc(proprio)  # and every reader of the proprio (condition, heads) its encoding
        cond = self.cond(torch.cat([lang, proprio], dim=-1)) if cfg.cond_dim else None
        voxels = self.voxelizer(points, colors)
        v = self.encoder(voxels, cond)
        logits = targets = v_ns = base = None
        field_ = v
        branch = cfg.predictor == "var"
        cached = self.use_kv_cache and not self.training
        if branch and cfg.branch_level == "coarse":
            v_ns, logits, targets = self.next_scale_refine(v, voxels, lang, cached=cached)
            base, field_ = v, v + v_ns
        q_trans = self.heads.translation(0, field_)
        fields = [field_]
        scene_box = torch.cat([self._lo, self._hi]).expand(B, 6)
        box, q_last, d_last = scene_box, q_trans, cfg.grid_size
        q_fine = extra = None
        if cfg.fine.grid_size:
            box = self.fine_box(q_trans.detach(), target_position)
            fine_voxels = self.fine_voxelizer(points, colors, boxes_B6=box)
            if cfg.fine.coarse_features:
                # the coarse Q as a heat map in [0, 1] (1 at the coarse argmax), detached: raw logits grow without
                # bound as the coarse cross-entropy falls and swamped the fine input (every head got worse, measured)
                p = torch.softmax(q_trans.detach().reshape(B, -1), dim=-1)
                heat = (p / p.amax(-1, keepdim=True)).view_as(q_trans).unsqueeze(1)
                coarse = torch.cat([field_, heat], dim=1)
                extra = self.coarse_at_fine(coarse, box)  # after the voxels' channels: only these need gradients
            cond_fine = cond
            if cond is not None and cfg.fine.context:
                cond_fine = cond + self.fine_context(global_max_pool(field_))
            v_fine = self.fine_encoder(fine_voxels, cond_fine, extra)
            if branch and cfg.branch_level == "fine":
                v_ns, logits, targets = self.next_scale_refine(v_fine, fine_voxels, lang, cached=cached)
                base, v_fine = v_fine, v_fine + v_ns
            q_fine = self.heads.translation(1, v_fine)
            fields.append(v_fine)
            q_last, d_last = q_fine, cfg.fine.grid_size
        if target_position is not None:  # teacher forcing: read the heads' local features at the label voxel
            index = self.voxel_of(target_position, box, d_last)
        else:
            index = q_last.detach().reshape(B, -1).argmax(-1)
        q_rot, q_open, q_collide = self.heads.actions(fields, index, lang, proprio, current_rot_bins)
        outs = [q_trans] + ([q_fine, box] if q_fine is not None else []) + [q_rot, q_open, q_collide, v, voxels]
        if logits is not None:
            outs += [logits, targets, v_ns, base]
        return tuple(outs)


# ======================================================================================
# Actor
# ======================================================================================
class GreedyAction(TensorDictModuleBase):
    """Argmax of each Q-function -> a keyframe action for the env (paper eq. (5)); the position is the centre of the
    last translation level's best voxel (``translation_decode="argmax"``) or the Q-weighted mean of the voxel centres
    around it (``"local_mean"``, :func:`nsactor.modules.q_heads.decode_translation`)."""

    def __init__(self, cfg: NSactorConfig):
        super().__init__()
        self.cfg = cfg
        self.fine = bool(cfg.fine.grid_size)
        self.in_keys = [A.Q_TRANS, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE] + ([A.Q_TRANS_FINE, A.FINE_BOX] if self.fine else [])
        self.out_keys = [(K.ACTION, f) for f in K.ACTION_FIELDS]
        self.register_buffer("_bounds", torch.tensor(cfg.bounds, dtype=torch.float32), persistent=False)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        q = td.get(A.Q_TRANS_FINE if self.fine else A.Q_TRANS)
        box = td.get(A.FINE_BOX) if self.fine else self._bounds.expand(q.shape[0], 6)
        pos = decode_translation(q, box, self.cfg.translation_decode)
        bins = td.get(A.Q_ROT).argmax(-1)
        quat = torch.from_numpy(discrete_euler_to_quat(bins.cpu().numpy(), ROTATION_RESOLUTION_DEG)).float()
        td.set((K.ACTION, K.POSITION), pos)
        td.set((K.ACTION, K.QUATERNION), quat.to(pos.device))
        td.set((K.ACTION, K.GRIPPER_OPEN), td.get(A.Q_OPEN).argmax(-1, keepdim=True))
        td.set((K.ACTION, K.IGNORE_COLLISIONS), td.get(A.Q_COLLIDE).argmax(-1, keepdim=True))
        return td


class NSactorActor(TensorDictSequential):
    """``q_network (PrepareInputs -> NSactorNet) -> GreedyAction`` as one TorchRL policy (works on unbatched env
    data). ``NSactorLoss`` runs the same ``q_network``.

    ``record_visuals=True`` keeps ``voxels`` and the Q volumes in the output (for rerun logging); otherwise the large
    intermediate tensors are dropped from what the policy returns to the env/collector.
    """

    def __init__(self, cfg: NSactorConfig, language_encoder=None, record_visuals: bool = False,
                 cached_inference: bool | None = None):
        self.cfg = cfg
        net = NSactorNet(cfg)
        net.use_kv_cache = cfg.kv_cache if cached_inference is None else cached_inference
        in_keys = [A.POINT_CLOUD, A.POINT_COLORS, A.LANG_EMBEDDING, K.PROPRIO, A.TARGET_POSITION, A.CURRENT_ROT_BINS]
        # strict=False: the teacher-forcing target is absent at inference and arrives as None
        qnet = TensorDictSequential(
            PrepareInputs(cfg, language_encoder),
            TensorDictModule(net, in_keys=in_keys, out_keys=net.output_keys(), strict=False),
        )
        super().__init__(qnet, GreedyAction(cfg))
        self.record_visuals = record_visuals

    @property
    def q_network(self) -> TensorDictSequential:
        return self.module[0]

    @property
    def net(self) -> NSactorNet:
        return self.module[0].module[1].module

    @property
    def prepare(self) -> PrepareInputs:
        return self.module[0].module[0]

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if A.TARGET_POSITION in td.keys():
            raise KeyError(f"{A.TARGET_POSITION!r} is the loss's teacher-forcing input; it must not reach the policy")
        td = super().forward(td, *args, **kwargs)
        if not self.training:
            drop = [VOLUME, VOLUME_NS, VOLUME_BASE, A.TOKEN_LOGITS, A.TOKEN_TARGETS, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE,
                    A.LANG_EMBEDDING, A.POINT_CLOUD, A.POINT_COLORS, A.CURRENT_ROT_BINS]
            if not self.record_visuals:
                drop += [A.VOXELS, A.Q_TRANS, A.Q_TRANS_FINE, A.FINE_BOX]
            td = td.exclude(*drop)
        if unbatched:
            td = td.squeeze(0)
            tensordict.update(td)
            return tensordict
        return td


# ======================================================================================
# Loss
# ======================================================================================
def coarse_voxel_centre(position_B3: torch.Tensor, lo_3: torch.Tensor, hi_3: torch.Tensor, d: int) -> torch.Tensor:
    """Centre ``[B, 3]`` of the voxel of a ``d^3`` grid over ``[lo, hi]`` that contains each position (clipped into
    the grid): where the fine cube of a label position is centred (``NSactorNet.fine_box`` before its jitter)."""
    size = (hi_3 - lo_3) / d
    idx = torch.floor((position_B3.float() - lo_3) / size).long().clamp(0, d - 1)
    return lo_3 + (idx.float() + 0.5) * size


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
            levels.append((td.get(A.Q_TRANS_FINE).reshape(B, -1), NSactorNet.voxel_of(position, td.get(A.FINE_BOX), d),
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
            if A.TOKEN_LOGITS in td.keys():  # where the branch's signal goes (issue 17)
                diag["acc_token"] = (td.get(A.TOKEN_LOGITS).argmax(-1) == td.get(A.TOKEN_TARGETS)).float().mean()
                v, v_ns = td.get(VOLUME_BASE).flatten(1), td.get(VOLUME_NS).flatten(1)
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


# ======================================================================================
# Factories
# ======================================================================================
def make_actor(cfg: NSactorConfig, language_encoder=None, **kw) -> NSactorActor:
    return NSactorActor(cfg, language_encoder, **kw)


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


__all__ = [
    "NSactorConfig", "FineLevelConfig", "NSactorNet", "NSactorActor", "NSactorLoss", "PrepareInputs",
    "GreedyAction", "make_actor", "make_loss", "make_optimizer", "count_parameters", "translation_index",
    "depth_to_world_points", "VOLUME", "MODEL_SCHEMA_VERSION", "NUM_ROTATION_BINS",
]
