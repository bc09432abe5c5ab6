"""The model's layout inside training checkpoints (its schema version) and the migration of older layouts.

Schema 3 held one ``NSactorNet`` behind ``PrepareInputs``; schema 4 holds the stages ``encoder``, ``refiner`` (absent
in the ablation) and ``heads``. A schema-3 checkpoint's model state and optimizer state are rewritten to schema 4
when it is loaded, so older checkpoints evaluate and resume as they were.
"""

from __future__ import annotations

import copy

MODEL_SCHEMA_VERSION = 4  # bump when the model's parameter layout or config schema changes

_V3_NET = "module.0.module.1.module."  # where schema 3 kept NSactorNet inside the actor
# NSactorNet's children -> (stage, name inside the stage)
_V3_CHILDREN = {
    "lang_norm": ("encoder", "lang_norm"), "proprio_enc": ("encoder", "proprio_enc"), "cond": ("encoder", "cond"),
    "voxelizer": ("encoder", "voxelizer"), "encoder": ("encoder", "unet"),
    "condenser": ("refiner", "condenser"), "expander": ("refiner", "expander"), "tokenizer": ("refiner", "tokenizer"),
    "transformer": ("refiner", "transformer"),
    "fine_voxelizer": ("heads", "fine_voxelizer"), "fine_encoder": ("heads", "fine_encoder"),
    "fine_context": ("heads", "fine_context"), "heads": ("heads", "q_heads"),
}


def stage_prefixes(predictor: str) -> dict[str, str]:
    """Where schema 4 keeps each stage's module inside the actor (``q_network`` is the actor's first child)."""
    names = ("encoder", "refiner", "heads") if predictor == "var" else ("encoder", "heads")
    return {name: f"module.0.module.{i + 1}.module." for i, name in enumerate(names)}


def _v3_key(key: str, prefixes: dict[str, str]) -> str:
    """A schema-3 key of the actor (without the loss's ``actor.`` prefix) -> its schema-4 key."""
    if not key.startswith(_V3_NET):
        return key  # outside the network (nothing holds state there today): unchanged
    child, _, rest = key[len(_V3_NET):].partition(".")
    if child not in _V3_CHILDREN:
        raise KeyError(f"schema-3 checkpoint entry {key!r}: unknown network part {child!r}")
    stage, name = _V3_CHILDREN[child]
    return f"{prefixes[stage]}{name}.{rest}"


def migrate_v3(data: dict, trainable: list[str] | None = None) -> dict:
    """A schema-3 training checkpoint as schema 4: the model's keys renamed, and (given ``trainable``, the names of
    the schema-4 loss's trainable parameters in registration order) the optimizer's per-parameter state reordered
    to that order (without ``trainable`` the optimizer state is dropped). The optimizer indexes its state by each
    parameter's position in ``parameters()``; schema 3 registered the stages as encoder, heads, refiner, schema 4 as
    encoder, refiner, heads."""
    cfg = dict(data["model_config"])
    prefixes = stage_prefixes(cfg.get("predictor", "var"))
    renamed = {}
    for key, value in data["loss_state"].items():
        if key.startswith("actor."):
            key = "actor." + _v3_key(key[len("actor."):], prefixes)
        renamed[key] = value
    out = dict(data)
    out["loss_state"] = renamed
    out["model_schema"] = MODEL_SCHEMA_VERSION
    if trainable is None:
        out["optimizer"] = None  # the policy alone (evaluation) needs no optimizer state
    elif data.get("optimizer") is not None:
        out["optimizer"] = _reorder_optimizer(data["optimizer"], [k for k in renamed if k in set(trainable)],
                                              list(trainable))
    return out


def _reorder_optimizer(state: dict, old_order: list[str], new_order: list[str]) -> dict:
    """The optimizer's state, indexed by the parameters' positions in ``old_order``, re-indexed by ``new_order``
    (the same names). One parameter group per ordering is assumed, as :func:`~.loss.make_optimizer` builds."""
    groups = state["param_groups"]
    n = sum(len(g["params"]) for g in groups)
    if sorted(old_order) != sorted(new_order) or len(old_order) != n:
        raise ValueError(f"schema-3 optimizer state holds {n} parameters, the checkpoint's model "
                         f"{len(old_order)} trainable ones and this model {len(new_order)}")
    if len(groups) != 1:
        raise ValueError(f"schema-3 optimizer state with {len(groups)} parameter groups cannot be migrated "
                         "(1 expected)")
    old_index = {name: i for i, name in enumerate(old_order)}
    out = copy.copy(state)
    out["state"] = {j: state["state"][old_index[name]] for j, name in enumerate(new_order)
                    if old_index[name] in state["state"]}
    out["param_groups"] = [dict(groups[0], params=list(range(n)))]
    return out
