"""PerAct's keyframe discovery heuristic ('heuristic' method of ``demo_loading_utils.keypoint_discovery``).

Written from its description (``anchors.md`` §1.5, ``rlbench-tasks.md`` §E): a frame ``i > 0`` is a keyframe if
(a) the gripper open state changes at ``i``, or (b) every joint velocity is within ``stopping_delta`` of zero, the
gripper state is constant over frames ``i-2 .. i+1``, ``i`` is not the second-to-last frame, and no stop was
detected in the previous ``stopped_buffer`` frames, or (c) ``i`` is the last frame. If the last two keyframes are
adjacent, the second-to-last is dropped.
"""

from __future__ import annotations

import numpy as np


def discover_keyframes(joint_velocities: np.ndarray, gripper_open: np.ndarray, stopping_delta: float = 0.1,
                       stopped_buffer: int = 4) -> list[int]:
    """Keyframe indices of a dense trajectory (``[T, 7]`` joint velocities, ``[T]`` gripper open states)."""
    vel = np.asarray(joint_velocities, dtype=np.float64)
    grip = np.asarray(gripper_open).astype(np.int64).reshape(-1)
    n = len(grip)
    if vel.shape[0] != n:
        raise ValueError(f"joint_velocities has {vel.shape[0]} frames but gripper_open has {n}")
    keyframes: list[int] = []
    buffer = 0
    prev = grip[0] if n else 0
    for i in range(n):
        steady_gripper = (
            i < n - 2 and i >= 2 and grip[i] == grip[i + 1] and grip[i] == grip[i - 1] and grip[i - 2] == grip[i - 1]
        )
        small = bool(np.all(np.abs(vel[i]) <= stopping_delta))
        stopped = buffer <= 0 and small and i != n - 2 and steady_gripper
        buffer = stopped_buffer if stopped else buffer - 1
        last = i == n - 1
        if i != 0 and (grip[i] != prev or last or stopped):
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
