"""Training checkpoints: written atomically, loaded with ``torch.load(..., weights_only=True)``.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts, so loading never unpickles arbitrary
objects. It holds the model and optimizer state, the step, every RNG state (torch, numpy, python) and the replay
sampler's generator state, the resolved config and the metrics so far, which is what ``resume=true`` needs to
continue a killed run exactly.
"""

from __future__ import annotations

import io
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from nsactor.envs.data.io import atomic_write_bytes

FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupted or of an unknown format (the message names the file)."""


def rng_state() -> dict[str, Any]:
    """Every global RNG state as weights_only-loadable values."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": _python_state_to_list(random.getstate()),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(_python_state_from_list(state["python"]))


def _python_state_to_list(state) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def _python_state_from_list(state) -> tuple:
    version, internal, gauss = state
    return version, tuple(internal), gauss


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (plus a format version) to ``path``."""
    buf = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, **payload}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike | bytes) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``), with clear errors.

    ``path`` may also be the file's bytes (how a checkpoint reaches Ray workers on machines without the file)."""
    if isinstance(path, bytes):
        source, path = io.BytesIO(path), Path(f"<checkpoint bytes, {len(path):,} B>")
    else:
        path = source = Path(path)
        if not path.exists():
            raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        data = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - garbage bytes make the (weights-only, code-free) unpickler raise
        # anything from UnpicklingError to IndexError or KeyError; every one of them means "not a checkpoint"
        raise CheckpointError(f"{path}: not a valid NSactor checkpoint (truncated, corrupted, or it holds objects "
                              f"other than tensors and plain containers): {err}") from err
    if not isinstance(data, dict) or data.get("format_version") != FORMAT_VERSION:
        found = data.get("format_version") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path}: checkpoint format {found!r}, expected {FORMAT_VERSION}")
    return data
