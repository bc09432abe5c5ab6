"""Deterministic episode seeds: episode ``i`` of task ``t`` gets the same scene for a given base seed, for every
method and whatever worker runs it (RLBench/PerAct evaluate on fixed test scenes)."""

from __future__ import annotations

import zlib

import numpy as np


def episode_seeds(seed: int, task: str, n: int, offset: int = 0) -> list[int]:
    """``n`` episode seeds for ``task`` (independent streams per task through a task-name hash)."""
    if n < 0:
        raise ValueError(f"number of episodes must be >= 0, got {n}")
    ss = np.random.SeedSequence([int(seed), zlib.crc32(task.encode())])
    seeds = ss.generate_state(n + offset, dtype=np.uint64) % np.uint64(2**62)
    return [int(s) for s in seeds[offset:]]
