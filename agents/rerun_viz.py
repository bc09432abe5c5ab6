"""Rerun logging of evaluated episodes: what the policy saw, what it valued and what it did.

Per keyframe step of an episode rollout: the policy cameras (RGB, depth, pinhole with pose), the world point cloud,
the voxel occupancy, the top translation-Q voxels as a coloured point cloud, the predicted and the expert gripper
poses, and the instruction and outcome as text. Model entries (voxels, Q values) are logged when the actor wrote
them into the rollout (``NSactorActor(record_visuals=True)``).

Quaternions: ours are wxyz, rerun's are xyzw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import torch
from nsactor.envs import keys as K
from nsactor.envs.geometry import SCENE_BOUNDS, voxel_index_to_point, wxyz_to_xyzw

from . import keys as A


def _np(x):
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _log_gripper(rec: rr.RecordingStream, path: str, pos, quat_wxyz, color) -> None:
    rec.log(path, rr.Transform3D(translation=_np(pos), quaternion=rr.Quaternion(xyzw=wxyz_to_xyzw(_np(quat_wxyz)))))
    # a small tool-frame glyph: fingers along tool y, approach along tool z
    rec.log(f"{path}/glyph", rr.Arrows3D(origins=np.zeros((3, 3)), vectors=np.eye(3) * 0.06,
                                         colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]))
    rec.log(f"{path}/marker", rr.Points3D(np.zeros((1, 3)), radii=0.012, colors=[color]))


def log_episode(rollout, path: str | Path, title: str, success: bool, instruction: str,
                bounds=SCENE_BOUNDS, top_k: int = 50) -> Path:
    """Write one episode rollout (a TensorDict of shape [T]) to an ``.rrd`` file at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("nsactor_eval", recording_id=title)
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    b = np.asarray(bounds)
    rec.log("world/bounds", rr.Boxes3D(centers=[(b[:3] + b[3:]) / 2], half_sizes=[(b[3:] - b[:3]) / 2],
                                       colors=[(80, 80, 200)]), static=True)
    rec.log("instruction", rr.TextLog(f"{title}: {instruction}"), static=True)
    T = rollout.batch_size[0]
    for t in range(T):
        step = rollout[t]
        rec.set_time("keyframe", sequence=t)
        cams = step[K.CAMERAS]
        for cam in cams.keys():
            c = cams[cam]
            ext = _np(c[K.EXTRINSICS])
            rgb = _np(c[K.RGB])
            rec.log(f"world/cameras/{cam}", rr.Transform3D(translation=ext[:3, 3], mat3x3=ext[:3, :3]))
            rec.log(f"world/cameras/{cam}", rr.Pinhole(image_from_camera=_np(c[K.INTRINSICS]),
                                                        resolution=[rgb.shape[1], rgb.shape[0]],
                                                        camera_xyz=rr.ViewCoordinates.RDF))
            rec.log(f"world/cameras/{cam}/rgb", rr.Image(rgb))
            rec.log(f"world/cameras/{cam}/depth", rr.DepthImage(_np(c[K.DEPTH]), meter=1.0))
            if K.POINTS in c.keys():
                pts = _np(c[K.POINTS]).reshape(-1, 3)
                keep = np.all((pts >= b[:3]) & (pts <= b[3:]), axis=1)
                rec.log(f"world/points/{cam}", rr.Points3D(pts[keep], colors=rgb.reshape(-1, 3)[keep], radii=0.003))
        if A.VOXELS in step.keys():
            vox = _np(step[A.VOXELS])  # [10, D, D, D]; channel 6 is occupancy (PerAct order)
            D = vox.shape[-1]
            occ = np.argwhere(vox[6] > 0)
            centers = voxel_index_to_point(occ, bounds, D)
            colors = (np.clip(vox[3:6, occ[:, 0], occ[:, 1], occ[:, 2]].T, 0, 1) * 255).astype(np.uint8)
            size = (b[3:] - b[:3]) / D
            rec.log("world/voxels", rr.Boxes3D(centers=centers, half_sizes=np.tile(size / 2, (len(occ), 1)),
                                              colors=colors))
        # translation Q of each level: the coarse grid over the scene, then the fine cube around the coarse choice
        levels = [(A.Q_TRANS, bounds, "world/q_trans_top")]
        if A.Q_TRANS_FINE in step.keys() and A.FINE_BOX in step.keys():
            box = _np(step[A.FINE_BOX]).astype(np.float64)
            rec.log("world/fine_box", rr.Boxes3D(centers=[(box[:3] + box[3:]) / 2],
                                                 half_sizes=[(box[3:] - box[:3]) / 2], colors=[(255, 255, 0)]))
            levels.append((A.Q_TRANS_FINE, box, "world/q_trans_fine_top"))
        for key, level_bounds, entity in levels:
            if key not in step.keys():
                continue
            q = _np(step[key])
            D = q.shape[-1]
            flat = q.reshape(-1)
            k = min(top_k, flat.size)
            top = np.argpartition(-flat, k - 1)[:k]
            idx = np.stack(np.unravel_index(top, q.shape), axis=-1)
            prob = np.exp(flat[top] - flat[top].max())
            heat = (np.stack([prob, 0.2 * np.ones_like(prob), 1 - prob], axis=-1) * 255).astype(np.uint8)
            rec.log(entity, rr.Points3D(voxel_index_to_point(idx, level_bounds, D), colors=heat, radii=0.006))
        act = step[K.ACTION]
        _log_gripper(rec, "world/gripper/predicted", act[K.POSITION], act[K.QUATERNION], (255, 160, 0))
        if K.EXPERT in step.keys() and bool(step[K.EXPERT, K.EXPERT_VALID]):
            e = step[K.EXPERT]
            _log_gripper(rec, "world/gripper/expert", e[K.POSITION], e[K.QUATERNION], (0, 200, 0))
        nxt = step["next"]
        flags = [f for f in K.FAILURE_FLAGS if bool(nxt[f])]
        rec.log("outcome", rr.TextLog(f"step {t}: success={bool(nxt[K.SUCCESS])} flags={flags or 'none'}"))
    rec.log("outcome", rr.TextLog(f"episode {'SUCCESS' if success else 'failure'} after {T} keyframes"))
    rec.disconnect()
    return path


def rrd_entities(path: str | Path) -> set[str]:
    """Entity paths stored in an ``.rrd`` file, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    schema = RrdReader(str(path)).store().schema()
    return {str(line).split("Entity path: ")[1].strip() for line in str(schema).splitlines() if "Entity path:" in line}


class RerunEpisodeLogger:
    """Evaluation episode hook (picklable): one ``.rrd`` per episode, ``<task>_<index>.rrd`` in ``folder``."""

    def __init__(self, folder: str | Path):
        self.folder = str(folder)

    def __call__(self, result, rollout) -> None:
        name = f"{result.task}_{result.index:03d}"
        log_episode(rollout, Path(self.folder) / f"{name}.rrd", name, result.success, result.instruction)


def show_recordings(folder: str | Path, mode: str = "spawn") -> None:
    """Open the saved recordings: ``spawn`` a native viewer, or ``serve`` them to a web viewer."""
    import shutil
    import subprocess

    files = sorted(str(p) for p in Path(folder).glob("*.rrd"))
    exe = shutil.which("rerun")
    if not files or exe is None:
        print(f"no recordings in {folder} or no rerun viewer on PATH")
        return
    args = [exe, *files] if mode == "spawn" else [exe, "--web-viewer", *files]
    print("opening:", " ".join(args[:3]), "..." if len(args) > 3 else "")
    subprocess.Popen(args)


def rerun_mode(value) -> str:
    """The ``rerun=`` option as one of off | save | spawn | serve (YAML reads a bare ``off`` as False)."""
    mode = "off" if value in (None, False, "", "false", "False", "none", "None") else str(value)
    if mode not in ("off", "save", "spawn", "serve"):
        raise ValueError(f"rerun must be one of off, save, spawn, serve; got {value!r}")
    return mode
