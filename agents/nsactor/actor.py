"""NSactor as a TorchRL policy: a ``TensorDictSequential`` of named stages, each a TensorDict module with declared
keys (defined once in :mod:`nsactor.agents.keys`).

    actor = TensorDictSequential(q_network, greedy)
    q_network = TensorDictSequential(prepare, encoder, refiner, heads)   # the ablation: no refiner

- ``actor.prepare`` (:class:`~.inputs.PrepareInputs`): cameras, proprio, gripper pose, instruction ->
  ``point_cloud``, ``point_colors``, ``lang_embedding``, ``current_rot_bins``.
- ``actor.encoder`` (:class:`~.networks.NSactorEncoder`): -> ``lang_features``, ``proprio_features``,
  ``condition``, ``voxels``, ``volume`` (the coarse feature volume ``[B, C, D, D, D]``).
- ``actor.refiner`` (:class:`~.networks.NextScaleRefiner`; ``None`` with ``predictor="none"``): ``volume`` ->
  ``action_field`` (``v + v_ns``), ``volume_ns``, ``token_logits``, ``token_targets``.
- ``actor.heads`` (:class:`~.networks.CascadeHeads`, the fine level inside): ``action_field`` (the ablation:
  ``volume``) -> ``q_trans``, ``q_trans_fine``, ``fine_box``, ``q_rot``, ``q_open``, ``q_collide``.
- ``actor.greedy`` (:class:`GreedyAction`): the Q-values -> ``("action", ...)``.

:class:`~.loss.NSactorLoss` runs ``actor.q_network`` with the label position as ``target_position``; any stage can
be replaced by a module of the same keys (``NSactorActor(cfg, refiner=...)``) or reused under another head.
"""

from __future__ import annotations

import torch
from nsactor.envs import keys as K
from nsactor.envs.geometry import discrete_euler_to_quat
from nsactor.modules.conventions import ROTATION_RESOLUTION_DEG
from nsactor.modules.q_heads import decode_translation
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential

from .. import keys as A
from .config import NSactorConfig
from .inputs import PrepareInputs
from .networks import CascadeHeads, NextScaleRefiner, NSactorEncoder

# what the policy drops from its output at inference: intermediate tensors nobody downstream of the env reads
# (kept in training mode, where the loss reads them; VISUAL_KEYS are kept with record_visuals=True)
INTERMEDIATE_KEYS = (A.LANG_FEATURES, A.PROPRIO_FEATURES, A.CONDITION, A.VOLUME, A.ACTION_FIELD, A.VOLUME_NS,
                     A.TOKEN_LOGITS, A.TOKEN_TARGETS, A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE, A.LANG_EMBEDDING,
                     A.POINT_CLOUD, A.POINT_COLORS, A.CURRENT_ROT_BINS)
VISUAL_KEYS = (A.VOXELS, A.Q_TRANS, A.Q_TRANS_FINE, A.FINE_BOX)


def make_encoder(cfg: NSactorConfig) -> TensorDictModule:
    """The encoder stage: prepared inputs -> instruction and proprio features, FiLM condition, voxels, volume."""
    out_keys = [A.LANG_FEATURES, A.PROPRIO_FEATURES] + ([A.CONDITION] if cfg.cond_dim else []) + [A.VOXELS, A.VOLUME]
    return TensorDictModule(NSactorEncoder(cfg), in_keys=[A.POINT_CLOUD, A.POINT_COLORS, A.LANG_EMBEDDING, K.PROPRIO],
                            out_keys=out_keys)


def make_refiner(cfg: NSactorConfig, cached_inference: bool | None = None) -> TensorDictModule | None:
    """The next-scale branch stage (``None`` for ``predictor="none"``): ``volume`` -> ``action_field`` and the token
    logits / targets of the auxiliary VAR loss. ``cached_inference`` overrides ``cfg.kv_cache``."""
    if cfg.predictor == "none":
        return None
    net = NextScaleRefiner(cfg)
    net.use_kv_cache = cfg.kv_cache if cached_inference is None else bool(cached_inference)
    return TensorDictModule(net, in_keys=[A.VOLUME, A.VOXELS, A.LANG_FEATURES],
                            out_keys=[A.ACTION_FIELD, A.VOLUME_NS, A.TOKEN_LOGITS, A.TOKEN_TARGETS])


def make_heads(cfg: NSactorConfig) -> TensorDictModule:
    """The heads stage (fine level included): the field -> every Q-value. Reads ``action_field`` behind a refiner,
    ``volume`` in the ablation; ``target_position`` (training) and ``current_rot_bins`` are optional inputs."""
    in_keys = {"field": A.ACTION_FIELD if cfg.predictor == "var" else A.VOLUME, "lang": A.LANG_FEATURES,
               "proprio": A.PROPRIO_FEATURES}
    if cfg.fine.grid_size:
        in_keys |= {"points": A.POINT_CLOUD, "colors": A.POINT_COLORS}
    if cfg.cond_dim:
        in_keys["cond"] = A.CONDITION
    in_keys |= {"target_position": A.TARGET_POSITION, "current_rot_bins": A.CURRENT_ROT_BINS}
    out_keys = [A.Q_TRANS] + ([A.Q_TRANS_FINE, A.FINE_BOX] if cfg.fine.grid_size else []) + [
        A.Q_ROT, A.Q_OPEN, A.Q_COLLIDE]
    # strict=False: the teacher-forcing target is absent at inference and arrives as None
    return TensorDictModule(CascadeHeads(cfg), in_keys=in_keys, out_keys=out_keys, strict=False)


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
    """``q_network (prepare -> encoder -> refiner -> heads) -> greedy`` as one TorchRL policy (also on unbatched env
    data); the ablation's ``q_network`` has no refiner. :class:`~.loss.NSactorLoss` runs the same ``q_network``.

    Args:
        cfg: the model's sizes (:class:`~.config.NSactorConfig`).
        language_encoder: computes ``lang_embedding`` from the ``instruction`` text when the input lacks it.
        record_visuals: keep ``voxels`` and the translation Q volumes in the policy's output (rerun logging);
            otherwise every intermediate tensor is dropped from what the policy returns at inference.
        cached_inference: the refiner's KV-cached inference (default ``cfg.kv_cache``).
        refiner: a TensorDict module that replaces the next-scale refiner (same keys: reads ``volume`` and writes
            ``action_field``; token logits / targets optional); needs ``cfg.predictor="var"``.

    Examples:
        >>> actor = NSactorActor(NSactorConfig.cpu())
        >>> [type(m.module).__name__ for m in (actor.encoder, actor.refiner, actor.heads)]
        ['NSactorEncoder', 'NextScaleRefiner', 'CascadeHeads']
        >>> NSactorActor(NSactorConfig.cpu(predictor="none")).refiner is None
        True
    """

    def __init__(self, cfg: NSactorConfig, language_encoder=None, record_visuals: bool = False,
                 cached_inference: bool | None = None, refiner: TensorDictModuleBase | None = None):
        if refiner is not None and cfg.predictor != "var":
            raise ValueError(f"a replacement refiner needs predictor='var' (the heads then read {A.ACTION_FIELD!r}), "
                             f"got predictor={cfg.predictor!r}")
        self.cfg = cfg
        refiner = refiner if refiner is not None else make_refiner(cfg, cached_inference)
        stages = [PrepareInputs(cfg, language_encoder), make_encoder(cfg)] + ([refiner] if refiner is not None else [])
        super().__init__(TensorDictSequential(*stages, make_heads(cfg)), GreedyAction(cfg))
        self.record_visuals = record_visuals

    @property
    def q_network(self) -> TensorDictSequential:
        return self.module[0]

    @property
    def prepare(self) -> PrepareInputs:
        return self.q_network.module[0]

    @property
    def encoder(self) -> TensorDictModule:
        return self.q_network.module[1]

    @property
    def refiner(self) -> TensorDictModuleBase | None:
        return self.q_network.module[2] if len(self.q_network.module) == 4 else None

    @property
    def heads(self) -> TensorDictModule:
        return self.q_network.module[-1]

    @property
    def greedy(self) -> GreedyAction:
        return self.module[1]

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        unbatched = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if unbatched else tensordict
        if A.TARGET_POSITION in td.keys():
            raise KeyError(f"{A.TARGET_POSITION!r} is the loss's teacher-forcing input; it must not reach the policy")
        td = super().forward(td, *args, **kwargs)
        if not self.training:
            td = td.exclude(*INTERMEDIATE_KEYS, *(() if self.record_visuals else VISUAL_KEYS))
        if unbatched:
            td = td.squeeze(0)
            tensordict.update(td)
            return tensordict
        return td


def make_actor(cfg: NSactorConfig, language_encoder=None, **kw) -> NSactorActor:
    return NSactorActor(cfg, language_encoder, **kw)
