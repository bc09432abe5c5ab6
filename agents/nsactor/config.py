"""NSactor's configuration: every size of the model in one dataclass, the ``paper`` and ``cpu`` presets, and the
module configs derived from it (a preset is just values; shapes of the inputs come from the env's specs)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from nsactor.envs import keys as K
from nsactor.modules.condenser import CondenserConfig
from nsactor.modules.conventions import SCENE_BOUNDS
from nsactor.modules.feature_field import FeatureFieldConfig
from nsactor.modules.language import VocabularyWhiteningConfig
from nsactor.modules.next_scale_transformer import NextScaleTransformerConfig
from nsactor.modules.proprio import ProprioEncodingConfig
from nsactor.modules.q_heads import TRANSLATION_DECODES, QHeadsConfig
from nsactor.modules.unet3d import UNet3DConfig
from nsactor.modules.voxelizer import NUM_VOXEL_CHANNELS, VoxelizerConfig
from nsactor.modules.vqvae import VQVAEConfig

PREDICTORS = ("var", "none")
TOKEN_MODES = ("soft", "hard")
COARSE_ENTRIES = ("conv", "pointwise")
LANG_NORMS = ("none", "whiten")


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
        # lambda_recon 0: the rendering loss cost steps and success at this budget (experiments M1 against N1);
        # the field stays built, `+model.overrides.field.lambda_recon=0.01` (GNFactor's weight) turns it on
        fld = FeatureFieldConfig.cpu(in_channels=16, d_feat=384, rays_per_step=32, n_coarse=16, n_importance=4,
                                     n_depth_guided=4, lambda_recon=0.0)
        base = cls(grid_size=16, feature_channels=16, unet_channels=(8, 16, 32, 64), voxel_features="local",
                   cond_dim=128, fine=FineLevelConfig(grid_size=16, half_size=0.16, jitter=0.04), map_size=16,
                   vqvae=vq, transformer=tr,
                   # spatial_pool=4: where things lie (slide's targets, the shelf) reaches the rotation heads
                   # (experiments D5)
                   heads=QHeadsConfig(hidden=256, trans_hidden=16, pool="local", spatial_pool=4,
                                      current_rotation=True),
                   condenser_hidden=32, condenser_reduced=2, field=fld, kv_cache=False,
                   # time_octaves=4: the task's step as a code (modules/proprio.py), so the policy stops predicting
                   # another step's target (experiments T4, T4 seed 1)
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
        # configs saved before the refiner became one stage between encoder and heads carry the level it refined;
        # "coarse" is what every stage sequence computes, the fine cube's refinement (experiments P22) is gone
        level = d.pop("branch_level", "coarse")
        if level != "coarse":
            raise ValueError(f"branch_level={level!r} is no longer supported (the next-scale branch refines the coarse "
                             f"volume, between the encoder and the heads); only 'coarse' configs load")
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

