"""Import RLBench / PerAct-format datasets into our dataset format (``python recipes/import_rlbench.py``).

Each episode becomes PerAct's keyframe transitions (``rlbench-format.md`` section 4): the keyframes are found with
PerAct's heuristic (``keyframes.discover_keyframes``) on the dense frames; row ``j`` observes frame ``k_{j-1}``
(frame 0 for ``j = 0``) and is labelled with keyframe ``k_j``:

- translation: ``gripper_pose[k][:3]`` (the tip's world position, metres; RLBench's world frame is ours: z up, table
  top at 0.75 m, PerAct's scene bounds);
- rotation: the quaternion normalised and sign-fixed (``qw >= 0``, PerAct), stored as wxyz, and PerAct's Euler bins;
- gripper: ``gripper_open`` of frame ``k``; collision flag: ``ignore_collisions`` of frame ``k - 1`` (the flag of
  the waypoint segment that led there; 0 where the field is absent, as in upstream RLBench's files);
- instruction: the variation's first description (PerAct and RVT train on ``descriptions[0]``).

With ``augment_every = n`` PerAct's demo augmentation adds a row for every ``n``-th frame that is not already a row,
labelled with the next keyframe (``is_keyframe = False``; PerAct: 10). Proprio is PerAct's low-dim state
(gripper open, both finger positions clipped to [0, 0.04], the time feature of the keyframe index).

Episodes written by our own exporter also carry the commanded keyframe in ``misc['nsactor_action']`` on keyframe
frames; ``labels='auto'`` uses it there (so a round trip gives our labels exactly) and PerAct's reached-pose labels
everywhere else, ``labels='reached'`` always uses PerAct's.

The import commits one episode at a time with the dataset writer's protocol (a killed import loses at most the
episodes in flight, a re-run continues), in episode order whatever the number of workers, and writes
``out/import.json`` (per episode: source folder, frames, keyframes, variation, instruction; skipped episodes with
their reasons).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from .. import keys as K
from ..geometry import normalize_quaternion, quat_to_discrete_euler, xyzw_to_wxyz
from ..keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, NERF_VALID, ROT_BINS
from ..registry import registered_tasks
from ..sim.robot import FINGER_MAX
from .io import atomic_write_json
from .keyframes import discover_keyframes
from .rlbench import EpisodeRef, RLBenchEpisode, find_episodes, ordered_results, read_episode, rlbench_to_opencv
from .storage import METADATA, DatasetError, DatasetSpec, DemoWriter, read_metadata, writer_lock

IMPORT_JSON = "import.json"
SOURCE = "rlbench"  # Episode.source of imported episodes
UNREGISTERED_TASK_ID = 1000  # task ids of tasks outside our registry start here (stored in the metadata)
LABELS = ("auto", "reached")


@dataclass
class ImportConfig:
    src: str
    out: str
    tasks: list[str] | None = None  # None: every task folder under src
    cameras: tuple[str, ...] = ("front",)
    workers: int = 1
    skip_bad: bool = False  # go on past a bad episode (listed in import.json) instead of stopping at it
    augment_every: int = 0  # PerAct demo augmentation rows (PerAct: 10); 0 = keyframe rows only
    episode_length: int = 25  # PerAct's time feature: (1 - j / (episode_length - 1)) * 2 - 1
    labels: str = "auto"  # auto | reached (see the module docstring)
    progress: bool = True

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        if not self.cameras:
            raise ValueError("cameras is empty; expected RLBench camera names, e.g. [front]")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers!r}: expected >= 1")
        if self.augment_every < 0 or self.episode_length < 2:
            raise ValueError(f"augment_every={self.augment_every!r} must be >= 0 and episode_length="
                             f"{self.episode_length!r} >= 2")
        if self.labels not in LABELS:
            raise ValueError(f"labels={self.labels!r}: expected one of {LABELS}")


def _quat_wxyz(xyzw: np.ndarray) -> np.ndarray:
    """RLBench's scalar-last quaternion -> ours (wxyz), normalised, sign fixed to w >= 0 (PerAct's sign fix)."""
    return normalize_quaternion(xyzw_to_wxyz(xyzw))


def transitions(ep: RLBenchEpisode, augment_every: int = 0) -> tuple[list[int], list[tuple[int, int, int, bool]]]:
    """PerAct's keyframes of ``ep`` and its rows as ``(observed frame, label keyframe, keyframe index, is_keyframe)``
    in frame order."""
    keyframes = discover_keyframes(ep.joint_velocities, ep.gripper_open)
    if not keyframes:
        raise DatasetError(f"{ep.ref.path}: no keyframes found in its {len(ep)} frames")
    starts = [0] + keyframes[:-1]
    rows = [(s, k, j, True) for j, (s, k) in enumerate(zip(starts, keyframes, strict=True))]
    if augment_every:
        for i in range(0, len(ep) - 1, augment_every):
            later = [j for j, k in enumerate(keyframes) if k > i]
            if i not in starts and later:
                rows.append((i, keyframes[later[0]], later[0], False))
    return keyframes, sorted(rows)


def label(ep: RLBenchEpisode, k: int, labels: str = "auto") -> tuple[dict[str, np.ndarray], str]:
    """The action fields of keyframe frame ``k`` (stored dtypes) and where they came from ("commanded" from our
    exports' ``misc``, or PerAct's "reached" pose)."""
    if labels == "auto" and k in ep.actions:
        a = ep.actions[k]
        pos, quat, grip, ic, source = a[:3], a[3:7], a[7], a[8], "commanded"
    else:
        pos, quat = ep.gripper_pose[k, :3], ep.gripper_pose[k, 3:]
        grip, ic, source = ep.gripper_open[k], ep.ignore_collisions[max(0, k - 1)], "reached"
    q = _quat_wxyz(quat)
    return {
        K.POSITION: np.asarray(pos, np.float32),
        K.QUATERNION: q.astype(np.float32),
        ROT_BINS: quat_to_discrete_euler(q),
        K.GRIPPER_OPEN: np.array([int(round(float(grip)))]),
        K.IGNORE_COLLISIONS: np.array([int(round(float(ic)))]),
    }, source


def episode_arrays(ep: RLBenchEpisode, task_id: int, spec: DatasetSpec, augment_every: int = 0,
                   episode_length: int = 25, labels: str = "auto") -> tuple[dict, dict]:
    """The rows of one episode as nested numpy arrays (``[rows, ...]`` per field, stored dtypes) and its
    ``import.json`` record. Numpy only: the import's worker processes are forked and never touch torch."""
    keyframes, plan = transitions(ep, augment_every)
    rows, sources = [], set()
    for frame, k, j, is_kf in plan:
        cams = {}
        for cam in spec.cameras:
            rgb = ep.rgb(cam, frame)
            if rgb.shape != (spec.image_size, spec.image_size, 3):
                raise DatasetError(f"{ep.ref.path / (cam + '_rgb') / f'{frame}.png'}: image is {rgb.shape[1]}x"
                                   f"{rgb.shape[0]}, expected {spec.image_size}x{spec.image_size} like the "
                                   f"dataset's first episode (never resample: depth is packed)")
            depth = ep.depth(cam, frame)
            if depth.shape != rgb.shape[:2]:
                raise DatasetError(f"{ep.ref.path / (cam + '_depth') / f'{frame}.png'}: depth is "
                                   f"{depth.shape[1]}x{depth.shape[0]}, rgb {rgb.shape[1]}x{rgb.shape[0]}")
            E, Kr, _, _ = ep.camera(cam, frame)
            E_cv, K_cv = rlbench_to_opencv(E, Kr)
            cams[cam] = {K.RGB: np.array(rgb, dtype=np.uint8), K.DEPTH: depth.astype(np.float16),
                         K.INTRINSICS: K_cv.astype(np.float32), K.EXTRINSICS: E_cv.astype(np.float32)}
        act, source = label(ep, k, labels)
        sources.add(source)
        fingers = np.clip(ep.gripper_joint_positions[frame], 0.0, FINGER_MAX)
        t = (1.0 - j / (episode_length - 1)) * 2.0 - 1.0
        rows.append({
            K.CAMERAS: cams,
            K.PROPRIO: np.array([ep.gripper_open[frame], fingers[0], fingers[1], t], dtype=np.float32),
            K.EE_POSE: np.concatenate([ep.gripper_pose[frame, :3],
                                       _quat_wxyz(ep.gripper_pose[frame, 3:])]).astype(np.float32),
            K.JOINT_POSITIONS: ep.joint_positions[frame].astype(np.float32),
            INSTRUCTION_ID: np.zeros(1, np.int64), EPISODE_ID: np.zeros(1, np.int64),
            K.TASK_ID: np.array([task_id]), K.VARIATION: np.array([ep.variation]),
            K.KEYFRAME_INDEX: np.array([j]), K.EPISODE_SEED: np.array([-1]),
            IS_KEYFRAME: np.array([is_kf]), NERF_VALID: np.zeros(1, bool), K.ACTION: act,
        })
    record = {"episode": ep.ref.name, "source": str(ep.ref.path), "task": ep.ref.task, "frames": len(ep),
              "keyframes": keyframes, "variation": ep.variation, "instruction": ep.descriptions[0],
              "rows": len(rows), "labels": "+".join(sorted(sources)),
              "ignore_collisions_field": ep.has_ignore_collisions}

    def stack(items):
        if isinstance(items[0], dict):
            return {key: stack([x[key] for x in items]) for key in items[0]}
        return np.stack(items)

    return stack(rows), record


def to_tensordict(arrays: dict) -> TensorDict:
    """Nested ``[rows, ...]`` numpy arrays -> the rows' TensorDict."""
    def convert(x):
        return {k: convert(v) for k, v in x.items()} if isinstance(x, dict) else torch.from_numpy(x)

    n = len(arrays[K.PROPRIO])
    return TensorDict(convert(arrays), batch_size=[n])


def episode_rows(ep: RLBenchEpisode, task_id: int, spec: DatasetSpec, augment_every: int = 0,
                 episode_length: int = 25, labels: str = "auto") -> tuple[TensorDict, dict]:
    """The dataset rows of one episode (stored dtypes) and its ``import.json`` record."""
    arrays, record = episode_arrays(ep, task_id, spec, augment_every, episode_length, labels)
    return to_tensordict(arrays), record


def _convert(job) -> tuple[int, dict | None, dict]:
    """One episode in a worker: ``(job index, row arrays or None, record or the skip reason)``. A bad episode is a
    ``DatasetError`` turned into a reason; anything else is a bug and propagates."""
    n, ref, task_id, spec, cfg = job
    try:
        ep = read_episode(ref, spec.cameras)
        arrays, record = episode_arrays(ep, task_id, spec, cfg["augment_every"], cfg["episode_length"],
                                        cfg["labels"])
        return n, arrays, record
    except DatasetError as err:
        return n, None, {"episode": ref.name, "source": str(ref.path), "task": ref.task, "reason": str(err)}


def _image_size(refs: list[EpisodeRef], camera: str, skip_bad: bool) -> int:
    """The image size of the first readable episode (with ``skip_bad``, bad ones before it are passed over)."""
    first = None
    for ref in refs:
        try:
            ep = read_episode(ref, (camera,))
            h, w = ep.rgb(camera, 0).shape[:2]
            if h != w:
                raise DatasetError(f"{ref.path / (camera + '_rgb') / '0.png'}: {w}x{h} images; expected square ones")
            return int(h)
        except DatasetError as err:
            if not skip_bad:
                raise
            first = first or err
    raise first


def task_ids_for(tasks: list[str], known: dict[str, int]) -> dict[str, int]:
    """Our registry's ``task_id`` for registered tasks; ids from ``UNREGISTERED_TASK_ID`` on for the others, stable
    across resumed imports (``known`` is the table already in the dataset)."""
    reg = registered_tasks()
    out = dict(known)
    for t in tasks:
        if t not in out:
            out[t] = reg.index(t) if t in reg else max([UNREGISTERED_TASK_ID - 1, *out.values()]) + 1
    return out


def import_rlbench(cfg: ImportConfig) -> dict:
    """Convert the episodes under ``cfg.src`` into a dataset at ``cfg.out``; returns the ``import.json`` record.
    Holds the folder's :func:`writer_lock`, as a collection does."""
    with writer_lock(cfg.out):
        return _import_rlbench(cfg)


def _import_rlbench(cfg: ImportConfig) -> dict:
    t0 = time.perf_counter()
    refs = find_episodes(cfg.src, cfg.tasks)
    if not refs:
        raise DatasetError(f"{cfg.src}: no episodes found for tasks {cfg.tasks or 'all'}")
    out = Path(cfg.out)
    settings = {"source": SOURCE, "src": str(Path(cfg.src).resolve()), "augment_every": cfg.augment_every,
                "episode_length": cfg.episode_length, "labels": cfg.labels}
    previous, known = {"episodes": []}, {}
    if (out / METADATA).exists():
        meta = read_metadata(out)
        known = meta.collection.get("task_ids", {})
        have = {k: meta.collection.get(k) for k in settings}
        if have != settings:
            raise DatasetError(f"{out / METADATA}: this dataset was imported with {have}; this run asks for "
                               f"{settings}; use another out folder")
        if (out / IMPORT_JSON).exists():
            previous = json.loads((out / IMPORT_JSON).read_text())
        image_size = meta.spec.image_size
    else:
        image_size = _image_size(refs, cfg.cameras[0], cfg.skip_bad)
    spec = DatasetSpec(cfg.cameras, image_size, nerf_views=0, nerf_image_size=image_size, nerf_semantics=False)
    ids = task_ids_for(list(dict.fromkeys(r.task for r in refs)), known)
    writer = DemoWriter(out, spec, capacity=max(1, 6 * len(refs)), collection=settings | {"task_ids": ids})
    index: dict[EpisodeRef, int] = {}
    per_task: dict[str, int] = {}
    for r in refs:  # the per-task episode index: the order of the source listing
        index[r] = per_task[r.task] = per_task.get(r.task, -1) + 1
    done = writer.committed()
    todo = [r for r in refs if index[r] not in done.get(r.task, set())]  # a re-run retries the skipped ones
    records = list(previous.get("episodes", []))
    skipped: list[dict] = []
    jobs = [(n, r, ids[r.task], spec, asdict(cfg)) for n, r in enumerate(todo)]

    def report(extra: dict | None = None) -> dict:
        res = {"src": settings["src"], "out": str(out), "cameras": list(cfg.cameras), "image_size": image_size,
               "labels": cfg.labels, "augment_every": cfg.augment_every, "task_ids": ids,
               "episodes": records, "skipped": skipped} | (extra or {})
        atomic_write_json(out / IMPORT_JSON, res)
        return res

    bar = tqdm(total=len(jobs), desc="import", disable=not cfg.progress)
    imported, rows_added = 0, 0
    try:
        # forked workers start at once (spawned ones re-import torch: about 8 s each, measured); they run numpy and
        # PIL only (episode_arrays), never torch, so forking this process is safe
        with ordered_results(_convert, jobs, cfg.workers, "fork") as results:
            for n, arrays, record in results:  # in job order: the storage is the same for any number of workers
                ref = todo[n]
                if arrays is None:
                    if not cfg.skip_bad:
                        report()
                        raise DatasetError(f"{record['reason']}\n(episode {ref.name}; rerun with skip_bad=true to "
                                           f"import the other episodes and list this one in {out / IMPORT_JSON})")
                    skipped.append(record)
                else:
                    rows = to_tensordict(arrays)
                    writer.add_demo(rows, ref.task, index[ref], -1, record["variation"], record["instruction"], [],
                                    source=SOURCE)
                    records.append(record | {"index": index[ref]})
                    imported += 1
                    rows_added += int(rows.batch_size[0])
                    report()
                bar.update(1)
    finally:
        bar.close()
        writer.close()
    seconds = time.perf_counter() - t0
    return report({"imported": imported, "rows_added": rows_added, "seconds": round(seconds, 2),
                   "episodes_per_second": round(imported / max(seconds, 1e-9), 3), "workers": cfg.workers})
