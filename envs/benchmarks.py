"""Simulator measurements used by ``recipes/benchmark.py suite=sim`` and by the pose-accuracy test."""

from __future__ import annotations

import time

import mujoco
import numpy as np

from .geometry import quat_multiply
from .sim.task import Keyframe


def random_reachable_goals(env, n: int, rng: np.random.Generator, max_tries: int = 20) -> list[Keyframe]:
    """``n`` goals above the table (z >= 0.85 m, clear of table-top props) whose IK converges from home.

    Orientations point down with a random yaw and up to 30 deg of tilt, the range keyframe tasks use.
    """
    goals = []
    home = env.sim.data.qpos.copy()
    tries = 0
    while len(goals) < n:
        tries += 1
        if tries > n * max_tries:
            raise RuntimeError(f"only {len(goals)} of {n} random goals were reachable")
        pos = np.array([rng.uniform(0.05, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(0.85, 1.35)])
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        tilt_axis = rng.normal(size=2)
        tilt_axis = np.append(tilt_axis / np.linalg.norm(tilt_axis), 0.0)
        tilt = np.radians(rng.uniform(0, 30))
        q_tilt = np.concatenate([[np.cos(tilt / 2)], np.sin(tilt / 2) * tilt_axis])
        q = quat_multiply(q_tilt, quat_multiply([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], [0.0, 1.0, 0.0, 0.0]))
        if env.ik.solve(home, pos, q, restarts=False).converged:
            goals.append(Keyframe(pos, q, gripper_open=1, ignore_collisions=1))
    return goals


def pose_accuracy(env, n: int = 200, seed: int = 0) -> dict[str, float]:
    """Execute ``n`` random reachable keyframes (each from home) and measure the reached TCP pose error."""
    rng = np.random.default_rng(seed)
    env.reset_scene(seed)
    goals = random_reachable_goals(env, n, rng)
    pos_err, rot_err, flags = [], [], 0
    for kf in goals:
        env.reset_scene(seed)
        out = env.executor.execute(kf)
        flags += out.ik_failed or out.unstable or out.exec_timeout
        pos_err.append(out.pos_error * 1000.0)
        rot_err.append(out.rot_error)
    pos_err, rot_err = np.asarray(pos_err), np.asarray(rot_err)
    return {
        "goals": n,
        "ee_pos_err_mm": float(np.median(pos_err)),
        "ee_rot_err_deg": float(np.median(rot_err)),
        "ee_pos_err_mm_max": float(pos_err.max()),
        "ee_rot_err_deg_max": float(rot_err.max()),
        "ee_pos_err_mm_p95": float(np.percentile(pos_err, 95)),
        "ee_rot_err_deg_p95": float(np.percentile(rot_err, 95)),
        "goals_with_flags": int(flags),
    }


def time_call(fn, repeats: int, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in milliseconds."""
    return interleaved_ms({"fn": fn}, repeats, 1, warmup)["fn"]


def interleaved_ms(fns: dict, rounds: int, calls: int = 1, warmup: int = 2) -> dict[str, float]:
    """Median wall time (ms) of each ``fns[name]()``, measured in alternating rounds of ``calls`` calls each.

    On a host whose speed drifts by tens of percent within minutes, timing one function after the other puts the
    drift into their difference; alternating rounds spread it over both.
    """
    if int(rounds) < 1 or int(calls) < 1:
        raise ValueError(f"rounds and calls must be >= 1, got rounds={rounds!r}, calls={calls!r}")
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(int(rounds)):
        for name, fn in fns.items():
            for _ in range(int(calls)):
                t0 = time.perf_counter()
                fn()
                times[name].append((time.perf_counter() - t0) * 1000.0)
    return {name: float(np.median(t)) for name, t in times.items()}


def physics_steps_per_second(env, steps: int = 5000) -> float:
    m, d = env.sim.model, env.sim.data
    t0 = time.perf_counter()
    mujoco.mj_step(m, d, nstep=steps)
    return steps / (time.perf_counter() - t0)
