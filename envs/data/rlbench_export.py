"""Export our demos in the RLBench / PerAct layout (``python recipes/export_rlbench.py``).

Our datasets hold keyframe rows only; RLBench's files hold every dense frame (one per 50 ms). So each demo is
re-simulated from its scene seed with the scripted expert (the same code path as collection), every recorded frame
(``ExecutionConfig.record_dt`` = 50 ms, RLBench's step) is rendered on RLBench's five cameras (our four policy
cameras and an overhead one at RLBench's pose), and the re-simulated keyframe rows are checked against the stored
ones (labels and images equal), so the export is the dataset's demos and not new ones.

Written per episode (``<out>/<task>/all_variations/episodes/episode<N>/``, PerAct's layout; ``rlbench.py``):
``low_dim_obs.pkl`` (a Demo of Observations under RLBench's class names: joint positions, velocities and actuator
forces, ``gripper_open`` (the command), ``gripper_pose`` (the tip's reached pose, xyz + quaternion xyzw),
``gripper_matrix``, finger positions, zero touch forces (we have no touch sensors), ``task_low_dim_state`` (the
plan's world state: free-body positions and wxyz quaternions, then articulation joints), ``ignore_collisions`` of
the keyframe being executed, and per camera the extrinsics, intrinsics and near/far in RLBench's convention),
``variation_descriptions.pkl``, ``variation_number.pkl``, and per camera ``<cam>_rgb`` / ``<cam>_depth`` PNGs.
Keyframe frames also carry the commanded keyframe in ``misc['nsactor_action']`` (RLBench's tools ignore it; our
importer uses it so a round trip gives our labels, not the reached poses, which differ by the execution error).
No masks are written. ``out/export.json`` lists every episode with its seed, frames and commanded keyframe frames.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np
import torch
from tqdm import tqdm

from .. import keys as K
from ..env import _CAMERA_MJCF_NAME
from ..experts import ExpertPolicy
from ..geometry import quat_to_matrix, wxyz_to_xyzw
from ..keys import IS_KEYFRAME
from ..multitask import MultiTaskEnv
from ..sim.arena import camera_planes
from ..sim.rendering import MultiCameraRenderer
from .collection import record_demo
from .io import atomic_write_json
from .plan import world_state
from .rlbench import (
    ACTION_MISC_KEY,
    ALL_VARIATIONS,
    EPISODES_FOLDER,
    RLBENCH_CAMERAS,
    Demo,
    Observation,
    encode_depth,
    opencv_to_rlbench,
    ordered_results,
    write_episode,
)
from .storage import DatasetError, open_storage, read_metadata

EXPORT_JSON = "export.json"



@dataclass
class ExportConfig:
    src: str
    out: str
    tasks: list[str] | None = None  # None: every task of the dataset
    cameras: tuple[str, ...] = RLBENCH_CAMERAS  # RLBench's loader expects all five
    workers: int = 1
    progress: bool = True

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        unknown = [c for c in self.cameras if c not in RLBENCH_CAMERAS]
        if unknown or not self.cameras:
            raise ValueError(f"cameras={list(self.cameras)}: expected a non-empty subset of {RLBENCH_CAMERAS}")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers!r}: expected >= 1")


_ENV: dict = {}  # per worker process: the env and renderer of the last job's settings


def _episode_folder(out, task: str, number: int) -> Path:
    return Path(out) / task / ALL_VARIATIONS / EPISODES_FOLDER / f"episode{number}"


def _camera_ids(model, cameras) -> list[int]:
    ids = []
    for c in cameras:
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, _CAMERA_MJCF_NAME.get(c, c))
        if cid < 0:
            raise DatasetError(f"camera {c!r} is not in the scene model")
        ids.append(cid)
    return ids


def export_episode(job: dict) -> dict:
    """Re-simulate one stored demo, render its dense frames and write its episode folder; returns its record."""
    spec = job["spec"]
    key = (job["task"], spec.image_size, job["max_keyframes"], spec.cameras)
    if _ENV.get("key") != key:  # one env at a time per process (jobs come task by task)
        if "env" in _ENV:
            _ENV["renderer"].close()
            _ENV["env"].close()
        env = MultiTaskEnv([job["task"]], cameras=spec.cameras, image_size=spec.image_size, nerf_views=0,
                           max_keyframes=job["max_keyframes"])
        model = env.task_env(job["task"]).sim.model
        _ENV.clear()
        _ENV.update(key=key, env=env, renderer=MultiCameraRenderer(model, spec.image_size, spec.image_size))
    env, renderer = _ENV["env"], _ENV["renderer"]
    e = env.task_env(job["task"])
    sim = e.sim
    cams = tuple(job["cameras"])
    ids = _camera_ids(sim.model, cams)
    frames: list[dict] = []

    def capture(_frame_index: int | None = None) -> None:
        sim.forward()  # cameras and geoms at the recorded state (as the env's observation renders them)
        shots = renderer.render(sim.data, ids)
        plan = e.expert_plan
        kf = plan[e.keyframe_index] if e.keyframe_index < len(plan) else None
        ws = world_state(e)
        frames.append({
            "shots": [(s.rgb.copy(), encode_depth(s.depth, *camera_planes(c)), s.extrinsics.astype(np.float64),
                       s.intrinsics.astype(np.float64)) for c, s in zip(cams, shots, strict=True)],
            "forces": sim.data.qfrc_actuator[sim.arm_dof_adr].astype(np.float64).copy(),
            "ignore_collisions": float(kf.ignore_collisions) if kf is not None else 0.0,
            "task_state": np.concatenate([ws.free_pos.ravel(), ws.free_quat.ravel(), ws.joints]).astype(np.float64),
        })

    e.executor.on_record = capture
    try:
        # the scene is the seed's; the executor's hook sees every recorded frame but frame 0, which the reset records
        # itself (routing it through the hook would add a frame-0 augmentation row to collections), so the reset is
        # wrapped for this one demo
        orig_reset = e.reset_scene

        def reset_and_capture(seed, variation=None, variation_offset=0):
            orig_reset(seed, variation, variation_offset)
            capture()

        e.reset_scene = reset_and_capture
        rows, success, variation, instruction = record_demo(env, ExpertPolicy(), job["task"], job["index"],
                                                            job["seed"], spec)
    finally:
        e.reset_scene = orig_reset
        e.executor.on_record = None
    stored = job["rows"]
    name = f"{job['task']} episode index {job['index']} (seed {job['seed']})"
    if not success or len(rows) != len(stored) or variation != job["variation"]:
        raise DatasetError(f"{job['src']}: re-simulating {name} gave {len(rows)} rows (success {success}, "
                           f"variation {variation}), the dataset holds {len(stored)} (variation {job['variation']}): "
                           f"the dataset was written by another version of the simulator")
    for f in (K.POSITION, K.QUATERNION, K.GRIPPER_OPEN, K.IGNORE_COLLISIONS):
        if not torch.equal(rows[K.ACTION, f], stored[K.ACTION, f]):
            raise DatasetError(f"{job['src']}: re-simulating {name} gave other {f!r} labels than the stored rows")
    for c in spec.cameras:
        if not torch.equal(rows[K.CAMERAS, c, K.RGB], stored[K.CAMERAS, c, K.RGB]):
            raise DatasetError(f"{job['src']}: re-simulating {name} rendered other {c!r} images than the stored "
                               f"rows (another renderer or simulator version)")

    tr = e.trajectory
    T = len(tr["time"])
    if len(frames) != T:
        raise RuntimeError(f"{name}: captured {len(frames)} frames for {T} recorded ones")
    commanded = np.flatnonzero(tr["keyframe_end"]).tolist()
    plan = list(e.expert_plan)
    observations = []
    for i in range(T):
        o = Observation()
        for c in RLBENCH_CAMERAS:  # RLBench strips the images from the pickle
            for kind in ("rgb", "depth", "mask", "point_cloud"):
                setattr(o, f"{c}_{kind}", None)
        pos, quat_wxyz = tr["tcp_pose"][i, :3].astype(np.float64), tr["tcp_pose"][i, 3:].astype(np.float64)
        xyzw = wxyz_to_xyzw(quat_wxyz)
        mat = np.eye(4)
        mat[:3, :3], mat[:3, 3] = quat_to_matrix(quat_wxyz), pos
        o.joint_velocities = tr["joint_velocities"][i].astype(np.float64)
        o.joint_positions = tr["joint_positions"][i].astype(np.float64)
        o.joint_forces = frames[i]["forces"]
        o.gripper_open = float(tr["gripper_open"][i])
        o.gripper_pose = np.concatenate([pos, xyzw])
        o.gripper_matrix = mat
        o.gripper_joint_positions = tr["finger_positions"][i].astype(np.float64)
        o.gripper_touch_forces = np.zeros(6)
        o.task_low_dim_state = frames[i]["task_state"]
        o.ignore_collisions = np.array(frames[i]["ignore_collisions"])
        misc = {}
        for c, (_, _, E, Kc) in zip(cams, frames[i]["shots"], strict=True):
            E_r, K_r = opencv_to_rlbench(E, Kc)
            misc.update({f"{c}_camera_extrinsics": E_r, f"{c}_camera_intrinsics": K_r,
                         f"{c}_camera_near": float(camera_planes(c)[0]), f"{c}_camera_far": float(camera_planes(c)[1])})
        if i in commanded:
            kf = plan[commanded.index(i)]
            misc[ACTION_MISC_KEY] = np.concatenate([np.asarray(kf.position, np.float64),
                                                    wxyz_to_xyzw(kf.quaternion),
                                                    [float(kf.gripper_open), float(kf.ignore_collisions)]])
        o.misc = misc
        observations.append(o)
    images = {c: ([f["shots"][j][0] for f in frames], [f["shots"][j][1] for f in frames]) for j, c in enumerate(cams)}
    folder = _episode_folder(job["out"], job["task"], job["number"])
    descriptions = e.task.instructions(variation)
    write_episode(folder, Demo(observations, random_seed=None, variation_number=variation), descriptions,
                  variation, images)
    return {"task": job["task"], "episode": folder.name, "number": job["number"], "index": job["index"],
            "seed": job["seed"],
            "variation": variation, "instruction": descriptions[0], "frames": T, "keyframes": commanded}


def export_rlbench(cfg: ExportConfig) -> dict:
    """Write the expert demos of dataset ``cfg.src`` in the PerAct layout under ``cfg.out``; returns the
    ``export.json`` record. Resumable: episodes already written (complete folders) are kept."""
    t0 = time.perf_counter()
    src = Path(cfg.src)
    meta = read_metadata(src)
    perturb = meta.collection.get("perturb") or {}
    if any(float(perturb.get(k, 0.0)) for k in ("translation_m", "rotation_deg")):
        raise DatasetError(f"{src}: holds DART-perturbed demos ({perturb}); the export re-simulates clean expert "
                           f"demos only")
    tasks = cfg.tasks or sorted({e.task for e in meta.episodes})
    episodes = [e for e in meta.episodes if e.task in tasks and e.source == "expert"]
    other = [e for e in meta.episodes if e.task in tasks and e.source != "expert"]
    missing = sorted(set(tasks) - {e.task for e in meta.episodes})
    if missing:
        raise DatasetError(f"{src}: has no demos of {missing} (tasks: {sorted({e.task for e in meta.episodes})})")
    data = open_storage(src, meta, verify=False)
    spec = replace(meta.spec, nerf_views=0)  # the re-simulation renders the policy cameras only
    max_keyframes = int(meta.collection.get("max_keyframes", 25))
    jobs = []
    for task in tasks:
        for n, ep in enumerate(sorted((e for e in episodes if e.task == task), key=lambda e: e.index)):
            rows = data[ep.start: ep.start + ep.rows]
            rows = rows[rows[IS_KEYFRAME].reshape(-1)].clone()
            jobs.append({"task": task, "index": ep.index, "seed": ep.seed, "variation": ep.variation, "number": n,
                         "rows": rows.select(K.ACTION, K.CAMERAS), "spec": spec, "cameras": cfg.cameras,
                         "max_keyframes": max_keyframes,
                         "src": str(src), "out": str(cfg.out)})
    out = Path(cfg.out)
    todo = [j for j in jobs if not _episode_folder(out, j["task"], j["number"]).is_dir()]
    records = []
    bar = tqdm(total=len(todo), desc="export", disable=not cfg.progress)
    try:  # spawned workers: each builds its own GL context
        with ordered_results(export_episode, todo, cfg.workers, "spawn") as results:
            for rec in results:
                records.append(rec)
                bar.update(1)
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    previous = {}
    if (out / EXPORT_JSON).exists():
        previous = {(r["task"], r["episode"]): r for r in json.loads((out / EXPORT_JSON).read_text())["episodes"]}
    previous.update({(r["task"], r["episode"]): r for r in records})
    res = {"src": str(src.resolve()), "cameras": list(cfg.cameras), "image_size": spec.image_size,
           "episodes": sorted(previous.values(), key=lambda r: (tasks.index(r["task"]) if r["task"] in tasks
                                                                else len(tasks), r["number"])),
           "skipped": [{"task": e.task, "index": e.index, "reason": f"source {e.source!r}: policy rollouts are not "
                        f"re-simulated"} for e in other],
           "exported": len(records), "seconds": round(seconds, 2),
           "episodes_per_second": round(len(records) / max(seconds, 1e-9), 3)}
    atomic_write_json(out / EXPORT_JSON, res)
    return res
