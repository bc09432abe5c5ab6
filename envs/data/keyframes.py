"""PerAct's keyframe discovery heuristic (the ``'heuristic'`` method of ``helpers/demo_loading_utils.py:
keypoint_discovery``), reproduced exactly, quirks included, so RLBench datasets imported here get PerAct's keyframes.

Written from its description (``rlbench-format.md`` §4.1, ``anchors.md`` §1.5). Frame ``i`` is *stopped* when no
stop was detected in the previous ``stopped_buffer`` frames, every joint velocity is within ``stopping_delta`` of
zero, ``i`` is not the second-to-last frame, and the gripper state is the same at ``i - 2, i - 1, i, i + 1`` (with
``i < T - 2``). A frame ``i > 0`` is a keyframe if the gripper state changes at ``i``, ``i`` is the last frame, or
``i`` is stopped. If the last two keyframes are adjacent, the second-to-last is dropped.

PerAct's quirk, kept for parity: at ``i = 0`` and ``i = 1`` the frames ``i - 1`` and ``i - 2`` are Python's negative
indices, i.e. the *last* frames of the episode. Frame 0 is never a keyframe, but a "stop" there still sets the
buffer and so blocks stops at frames 1-4; a stop at frame 1 can be a keyframe if the episode ends in the gripper
state it starts in.
"""

from __future__ import annotations

import numpy as np


def discover_keyframes(joint_velocities: np.ndarray, gripper_open: np.ndarray, stopping_delta: float = 0.1,
                       stopped_buffer: int = 4) -> list[int]:
    """Keyframe indices of a dense trajectory (``[T, J]`` joint velocities, ``[T]`` gripper open states)."""
    vel = np.asarray(joint_velocities, dtype=np.float64)
    grip = np.asarray(gripper_open, dtype=np.float64).reshape(-1)
    n = len(grip)
    if vel.ndim != 2 or vel.shape[0] != n:
        raise ValueError(f"joint_velocities has shape {tuple(vel.shape)}; expected [{n}, J] for the {n} frames of "
                         f"gripper_open")
    keyframes: list[int] = []
    buffer = 0
    prev = grip[0] if n else 0.0
    for i in range(n):
        # grip[i - 1] and grip[i - 2] wrap to the episode's end at i = 0, 1 (PerAct indexes a Python list)
        steady_gripper = i < n - 2 and grip[i] == grip[i + 1] and grip[i] == grip[i - 1] and grip[i - 2] == grip[i - 1]
        small = bool(np.all(np.abs(vel[i]) <= stopping_delta))  # np.allclose(v, 0, atol=delta); NaN is not small
        stopped = buffer <= 0 and small and i != n - 2 and steady_gripper
        buffer = stopped_buffer if stopped else buffer - 1
        if i != 0 and (grip[i] != prev or i == n - 1 or stopped):
            keyframes.append(i)
        prev = grip[i]
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes


def matches_commanded(discovered: list[int], commanded: list[int], tolerance: int = 1) -> bool:
    """True if the discovered keyframes are the commanded ones: same count, each within ``tolerance`` frames."""
    if len(discovered) != len(commanded):
        return False
    return all(abs(a - b) <= tolerance for a, b in zip(discovered, commanded, strict=True))
