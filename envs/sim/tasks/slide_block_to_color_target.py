"""slide_block_to_color_target (RLBench, PerAct fork): push a block onto one of four coloured targets.

Geometry, variations, instructions, success sensors and expert paths follow ``rlbench-tasks.md`` §9 (task-base
'rel' coordinates). The expert closes the gripper at the start pose (RLBench half-closes, ``close_gripper(0.5)``;
our action space has open/closed only) and pushes with the closed fingers along straight lines
(``ignore_collisions``). The gripper yaw keeps the wide side of the closed fingers facing the push direction.
``replan`` is the same expert planned from the block's current pose (DAgger labels for states off the fixed path).
"""

from __future__ import annotations

import numpy as np

from ...geometry import in_bounds, quat_angle_deg, quat_to_matrix
from ..props import add_sensor, attach_free, attach_static, box, flat_target
from ..task import Keyframe, Task

BLOCK_HALF = 0.05625 / 2  # RLBench block: 0.05625 m cube, 0.356 kg
BLOCK_MASS = 0.356
BLOCK_REL = (0.025, -0.025)
TARGETS = (  # (colour name, rgb, rel xy): fixed layout, RLBench target1..4
    ("green", (0.0, 0.68, 0.0), (0.025, 0.150)),
    ("blue", (0.0, 0.0, 0.85), (0.225, 0.075)),
    ("pink", (1.0, 0.078, 0.57), (0.025, -0.300)),
    ("yellow", (1.0, 0.76, 0.0), (-0.219, -0.129)),
)
# Push paths per variation: (rel x, rel y) of the TCP from RLBench's point{i}a.. waypoints, plus the push axis the
# closed fingers face at that point (0: x, 1: y in the base frame). The wrist turns only on the "go around" move,
# away from the block; turning while touching it swept it off course (measured).
PATHS = (
    ((0.028, -0.102, 1), (0.028, 0.145, 1)),
    ((-0.072, -0.027, 0), (0.178, -0.027, 0), (0.078, -0.027, 0), (0.221, -0.154, 1), (0.225, 0.070, 1)),
    ((0.022, 0.052, 1), (0.022, -0.295, 1)),
    ((0.078, -0.027, 0), (-0.172, -0.027, 0), (-0.072, -0.027, 0), (-0.215, 0.100, 1), (-0.219, -0.124, 1)),
)
# TCP height while pushing (RLBench 0.027); the hand's underside is 3.7 cm above the TCP and must clear the block's
# top by a few mm (pushing lower, the hand hit the block, measured), so taller blocks are pushed higher.
PUSH_Z = 0.027
HAND_ABOVE_TCP = 0.037
# Block-table friction 0.5 (MuJoCo takes the larger of the two geoms'): a cube pushed at height h tips over when
# mu * h > half its width, and the closed fingers touch it up to its top; with mu = 1 it tipped (measured).
BLOCK_FRICTION = (0.4, 0.005, 0.0001)


# Replanning from the current state (``replan``: DAgger labels for states off the fixed path). Measured on the expert's
# own pushes (40 of them, 8 seeds): while pushing, the block's centre is 3.9 cm ahead of the TCP along the push axis.
# RLBench's paths start a push 5.3-9.7 (x) / 7.7 (y) cm behind the block's centre and end it 4.7 (x) / 0.5 (y) cm short
# of the target's centre (x pushes leave the block at the target, y pushes 3.5 cm past it). The replanned pushes start
# 7.7 cm behind on both axes and end where the fixed paths end: from the initial scene the same pushes, their ends
# within 3 mm and their starts within 2.4 cm of the paths above (the detour may route differently).
CONTACT = 0.039
PUSH_START = (0.077, 0.077)
PUSH_END = (0.047, 0.005)
AXIS_DONE = 0.045  # |block - target| along an axis that needs no push (success: the block overlaps the 10 cm sensor)
CLEARANCE = 0.065  # a non-pushing move at push height keeps the TCP this far (xy) from the block's centre
DETOUR = 0.11  # radius of the waypoints around the block a move goes through instead of sweeping it
LIFT_CLEARANCE = 0.04  # a lift clears the block's top by this (the fingertips are at the TCP)
HIGH = 0.05  # a TCP this far above push height comes down from above (the planner's descent), clear of the block


def _segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Distance from point ``c`` to the segment ``a``-``b`` (2D)."""
    ab = b - a
    u = 0.0 if not ab @ ab else float(np.clip((c - a) @ ab / (ab @ ab), 0.0, 1.0))
    return float(np.linalg.norm(a + u * ab - c))


def _descent_clear(a: np.ndarray, b: np.ndarray, block: np.ndarray, half: float) -> bool:
    """The straight move ``a`` -> ``b`` (3D) never brings the fingertips over the block's footprint (its corners plus
    the fingers' 1.5 cm) lower than 1 cm above its top."""
    u = np.linspace(0.0, 1.0, 81)[:, None]
    p = a + u * (b - a)
    over = np.linalg.norm(p[:, :2] - block, axis=1) < half * np.sqrt(2.0) + 0.015
    return bool(np.all(~over | (p[:, 2] >= 2 * half + 0.01)))


def detour(start: np.ndarray, goal: np.ndarray, block: np.ndarray) -> list[np.ndarray] | None:
    """The shortest xy route from ``start`` to ``goal`` through waypoints on a circle of radius ``DETOUR`` around the
    block whose every segment keeps ``CLEARANCE`` from it (a first segment may also start closer and move away).
    Returns the waypoints between start and goal (none when the straight move is clear) or None when no route
    exists."""
    ring = [block + DETOUR * np.array([np.cos(k * np.pi / 4), np.sin(k * np.pi / 4)]) for k in range(8)]
    nodes = [start, *ring, goal]
    n = len(nodes)

    def clear(i, j):
        limit = CLEARANCE if i else min(CLEARANCE, float(np.linalg.norm(start - block))) - 1e-6
        return _segment_distance(nodes[i], nodes[j], block) >= limit

    dist, prev, todo = [np.inf] * n, [-1] * n, set(range(n))
    dist[0] = 0.0
    while todo:  # Dijkstra over 10 nodes
        i = min(todo, key=lambda k: dist[k])
        todo.discard(i)
        if not np.isfinite(dist[i]) or i == n - 1:
            break
        for j in todo:
            if clear(i, j):
                dj = dist[i] + float(np.linalg.norm(nodes[j] - nodes[i]))
                if dj < dist[j]:
                    dist[j], prev[j] = dj, i
    if not np.isfinite(dist[-1]):
        return None
    route, k = [], prev[-1]
    while k > 0:
        route.append(nodes[k])
        k = prev[k]
    return route[::-1]


class SlideBlockToColorTarget(Task):
    name = "slide_block_to_color_target"
    num_variations = 4
    variation_names = tuple(t[0] for t in TARGETS)
    templates = (
        "slide the block to %s target",
        "slide the block onto the %s square",
        "push the block until it is sitting on top of the %s target",
        "slide the block towards the %s plane",
        "cover the %s target with the block by pushing the block in its direction",
    )
    base_yaw_range = (-np.pi, np.pi)
    block_scale = 1.0  # the generalization variants (slide_block_large/small) change this

    def build(self, arena, base) -> None:
        half = BLOCK_HALF * self.block_scale
        attach_free(arena, box("block", (half, half, half), rgba=(0.75, 0.1, 0.1), mass=BLOCK_MASS,
                                 friction=BLOCK_FRICTION), pos=(0, 0, -1))
        for i, (color, rgb, (x, y)) in enumerate(TARGETS):
            attach_static(base, flat_target(f"{color}_target", (0.05, 0.05), rgb), pos=(x, y, 0.0))
            add_sensor(base, f"success{i + 1}", pos=(x, y, 0.05), half_size=(0.05, 0.05, 0.05))

    def init_episode(self, sim, variation, rng) -> None:
        half = BLOCK_HALF * self.block_scale
        pos, quat = self.to_world(sim, (*BLOCK_REL, half + 0.001))
        sim.set_free_pose("block/", pos, quat)

    def success(self, sim) -> bool:
        return sim.overlaps("block/", f"success{self.variation + 1}")

    def _push_z(self) -> float:
        return max(PUSH_Z, 2 * BLOCK_HALF * self.block_scale + 0.008 - HAND_ABOVE_TCP)

    def _push_quat(self, sim, axis: int) -> np.ndarray:
        # tool x along the push axis, so the wide side of the closed fingers (tool y) faces the block
        _, base_quat = sim.body_pose(self.BASE)
        base_yaw = 2.0 * np.arctan2(base_quat[3], base_quat[0])
        return self.grasp_quat_topdown(base_yaw + (0.0 if axis == 0 else np.pi / 2))

    def expert_keyframes(self, sim) -> list[Keyframe]:
        return [self._push_keyframe(sim, (x, y), self._push_quat(sim, axis), self._push_z(), int(k > 0))
                for k, (x, y, axis) in enumerate(PATHS[self.variation])]

    def _push_keyframe(self, sim, xy, quat, height: float, ignore: int = 1) -> Keyframe:
        pos, _ = self.to_world(sim, (xy[0], xy[1], height))
        return Keyframe(pos, quat, gripper_open=0, ignore_collisions=ignore)

    def _approach(self, tcp, tcp_quat, start, quat, block_xy, high: bool, z: float) -> list[tuple] | None:
        """The moves ``(xy, quat, height, ignore_collisions)`` that bring the TCP to the push start ``start`` without
        sweeping the block (None: no clear route). Moves are straight and kept clear of the block, except a descent
        from above that passes clear of it: the planner's, as the fixed path's first keyframe."""
        half = BLOCK_HALF * self.block_scale
        if high and _descent_clear(tcp, np.array([start[0], start[1], z]), block_xy, half):
            return [(start, quat, z, 0)]
        if high or np.linalg.norm(tcp[:2] - block_xy) < CONTACT - 0.007:
            # Above the block, or the fingers beside it, closer than a push's contact (a move at push height dragged
            # it in 2 of 30 noisy episodes): lift clear of its top, move above the push start, come down.
            lift = max(tcp[2], 2 * half + LIFT_CLEARANCE)
            moves = [] if high else [(tcp[:2], tcp_quat, lift, 1)]
            return moves + [(start, quat, lift, 1), (start, quat, z, 1)]
        route = detour(tcp[:2], start, block_xy)
        return None if route is None else [(w, quat, z, 1) for w in [*route, start]]

    def replan(self, sim) -> list[Keyframe] | None:
        """Pushes from the block's current pose: along base x, then y, each axis whose block-to-target distance exceeds
        ``AXIS_DONE``; each push starts behind the block (reached around it through ``detour`` waypoints unless the
        closed fingers already sit behind it, aligned) and ends short of the target as the fixed paths do. None when
        the block tipped over or left the table, or no route or pose is reachable."""
        half = BLOCK_HALF * self.block_scale
        block_world, block_quat = sim.body_pose("block/")
        block = self.to_base(sim, block_world)
        up = quat_to_matrix(block_quat)[2]  # the world-z component of each of the cube's axes
        if abs(block[2] - half) > 0.01 or np.degrees(np.arccos(np.clip(np.abs(up).max(), -1.0, 1.0))) > 20:
            return None  # tipped (no face points up) or lifted off the table
        if self.success(sim):
            return []
        target = np.array(TARGETS[self.variation][2])
        todo = [a for a in (0, 1) if abs(target[a] - block[a]) > AXIS_DONE]
        if not todo:
            return None  # near the target on both axes but not on it: this expert has no move for that
        z = self._push_z()
        tcp_world, tcp_quat = sim.tcp_pose()
        tcp = self.to_base(sim, tcp_world)
        bxy, keyframes = block[:2].copy(), []
        if np.linalg.norm(tcp[:2] - bxy) < CONTACT - 0.007 and sim.grasping("block/"):
            return None  # wedged between the fingers (both pads also touch it in a clean push, from 3.9 cm)

        high = tcp[2] > z + HIGH  # coming down from above (the start pose), not yet at push height
        for a in todo:
            s, lat = np.sign(target[a] - bxy[a]), 1 - a
            quat = self._push_quat(sim, a)
            start, end = bxy.copy(), bxy.copy()
            start[a] = bxy[a] - s * PUSH_START[a]
            end[a] = target[a] - s * PUSH_END[a]
            ahead = s * (bxy[a] - tcp[a])  # how far the block is ahead of the TCP along the push
            aligned = (abs(tcp[lat] - bxy[lat]) < 0.012 and CONTACT - 0.012 < ahead < PUSH_START[a] + 0.02
                       and abs(tcp[2] - z) < 0.01 and min(quat_angle_deg(tcp_quat, quat),
                                                          180.0 - quat_angle_deg(tcp_quat, quat)) < 15.0)
            if not aligned:
                approach = self._approach(tcp, tcp_quat, start, quat, bxy, high, z)
                if approach is None:
                    return None
                keyframes += [self._push_keyframe(sim, *w) for w in approach]
            keyframes.append(self._push_keyframe(sim, end, quat, z))
            bxy[a] = end[a] + s * CONTACT  # where the push leaves the block, and the TCP behind it
            tcp, tcp_quat, high = np.array([end[0], end[1], z]), quat, False
        if not all(in_bounds(k.position) for k in keyframes):
            return None  # a route or push outside the scene bounds: the executor would refuse it
        return keyframes


class SlideBlockLarge(SlideBlockToColorTarget):
    """Generalization variant "slide (L)" (paper Table III, evaluation only): the block is 1.25x larger
    (0.0703 m cube, same mass); layout, targets, instructions and expert paths are unchanged."""

    name = "slide_block_large"
    eval_only = True
    block_scale = 1.25


class SlideBlockSmall(SlideBlockToColorTarget):
    """Generalization variant "slide (S)" (paper Table III, evaluation only): the block is 0.75x smaller
    (0.0422 m cube, same mass); layout, targets, instructions and expert paths are unchanged."""

    name = "slide_block_small"
    eval_only = True
    block_scale = 0.75


TASKS = (SlideBlockToColorTarget, SlideBlockLarge, SlideBlockSmall)
