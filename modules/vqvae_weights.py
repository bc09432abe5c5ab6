"""State-dict checks for the VQVAE and VAR's checkpoint files.

:func:`check_state_dict` accepts a state dict only if it has exactly a model's keys and shapes (else
:class:`CheckpointMismatchError` lists the missing, unexpected and mismatched keys); :func:`_unwrap_state_dict`
finds the state dict inside a loaded checkpoint file (raw, as VAR's release, or nested under a common key).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn as nn

__all__ = ["CheckpointMismatchError", "check_state_dict"]


class CheckpointMismatchError(ValueError):
    """A state dict does not match a model key-for-key and shape-for-shape."""

    def __init__(self, missing: list[str], unexpected: list[str], mismatched: list[tuple[str, tuple, tuple]],
                 source: str = "checkpoint") -> None:
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched

        def show(items: list, limit: int = 20) -> str:
            head = ", ".join(str(i) for i in items[:limit])
            return head + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")

        parts = [f"{source} does not match the model state dict"]
        if missing:
            parts.append(f"missing keys ({len(missing)}): {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {show(unexpected)}")
        if mismatched:
            parts.append(
                f"shape mismatches ({len(mismatched)}): "
                + show([f"{k}: checkpoint {tuple(a)} vs model {tuple(b)}" for k, a, b in mismatched])
            )
        super().__init__("; ".join(parts))


def check_state_dict(model: nn.Module, state_dict: Mapping[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Raise :class:`CheckpointMismatchError` unless ``state_dict`` has exactly the model's keys and shapes."""
    if not isinstance(state_dict, Mapping):
        raise TypeError(f"{source}: expected a mapping of parameter names to tensors, got {type(state_dict).__name__}")
    bad = [k for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise TypeError(f"{source}: non-tensor values under keys {bad[:10]}")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    mismatched = [
        (k, tuple(state_dict[k].shape), tuple(expected[k].shape))
        for k in sorted(set(expected) & set(state_dict))
        if state_dict[k].shape != expected[k].shape
    ]
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(missing, unexpected, mismatched, source)


_NESTING_KEYS = ("state_dict", "model", "vae", "module", "vae_wo_ddp", "vae_local")


def _unwrap_state_dict(obj: object, source: str) -> Mapping[str, torch.Tensor]:
    """A raw state dict, or one nested under a common key (VAR's file is raw: train.py and the demo do
    ``vae.load_state_dict(torch.load(path), strict=True)``)."""
    if not isinstance(obj, Mapping):
        raise TypeError(f"{source}: expected a state dict (mapping), got {type(obj).__name__}")
    if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj
    for key in _NESTING_KEYS:
        if isinstance(obj.get(key), Mapping):
            return _unwrap_state_dict(obj[key], f"{source}[{key!r}]")
    raise TypeError(
        f"{source}: not a state dict of tensors and none of the nesting keys {_NESTING_KEYS} holds one "
        f"(top-level keys: {list(obj)[:10]})"
    )

