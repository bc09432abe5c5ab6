"""NSactor: configuration, the actor's TensorDict stages, the loss and the optimizer.

The package splits by concern (as LeRobot's configuration / modeling and TorchRL's objectives):
:mod:`.config` (sizes and presets), :mod:`.inputs` (observation -> point cloud and instruction embedding),
:mod:`.networks` (the plain ``nn.Module`` of each stage), :mod:`.actor` (the stages as TensorDict modules and the
policy), :mod:`.loss` (the ``LossModule`` and the optimizer), :mod:`.schema` (the checkpoint schema and the
migration of older layouts). Every public name is importable from here.
"""

from nsactor.modules.conventions import NUM_ROTATION_BINS

from ..keys import ACTION_FIELD, VOLUME, VOLUME_NS
from .actor import GreedyAction, NSactorActor, make_actor, make_encoder, make_heads, make_refiner
from .config import COARSE_ENTRIES, LANG_NORMS, PREDICTORS, TOKEN_MODES, FineLevelConfig, NSactorConfig
from .inputs import PrepareInputs, depth_to_world_points
from .loss import (
                   LOSS_KEYS,
                   OPTIMIZERS,
                   NSactorLoss,
                   count_parameters,
                   make_loss,
                   make_optimizer,
                   soft_cross_entropy,
                   trainable_parameters,
                   translation_index,
)
from .networks import CascadeHeads, NextScaleRefiner, NSactorEncoder, coarse_voxel_centre, voxel_of
from .schema import MODEL_SCHEMA_VERSION, migrate_v3

__all__ = [
    "NSactorConfig", "FineLevelConfig", "PREDICTORS", "TOKEN_MODES", "COARSE_ENTRIES", "LANG_NORMS",
    "PrepareInputs", "depth_to_world_points",
    "NSactorEncoder", "NextScaleRefiner", "CascadeHeads", "coarse_voxel_centre", "voxel_of",
    "NSactorActor", "GreedyAction", "make_actor", "make_encoder", "make_refiner", "make_heads",
    "NSactorLoss", "LOSS_KEYS", "make_loss", "make_optimizer", "OPTIMIZERS", "trainable_parameters",
    "count_parameters", "translation_index", "soft_cross_entropy",
    "MODEL_SCHEMA_VERSION", "migrate_v3", "NUM_ROTATION_BINS", "VOLUME", "VOLUME_NS", "ACTION_FIELD",
]
