"""Demonstration storage: one row per keyframe transition, memory-mapped on disk; the writer and the verifier.

Loading and sampling (``load_demos``) live in ``sampling.py``.

Layout of a dataset folder ``DIR``::

    DIR/metadata.json       schema version, tasks, episode table (seeds, variations, rows), counts, camera setup,
                            package version, per-field checksums of the committed rows
    DIR/instructions.json   instruction vocabulary (the stored ``instruction_id`` indexes it)
    DIR/semantics.json      semantic label vocabulary of the neural-field views
    DIR/storage/            one memory-mapped file per field (TensorDict memmap layout, one row per transition)
    DIR/collect_stats.json  written by each collection run

Commit protocol: a demo's rows are written after the committed rows, then ``metadata.json`` (the only place the
number of committed rows is read from) is replaced atomically. A process killed at any point leaves a valid
dataset: rows past the committed count are ignored and overwritten by the next run.

Strings never go into the storage (a memory-mapped TensorDict keeps only the first string of a non-tensor field):
instructions are stored as ids into ``instructions.json``; tasks as their registry ``task_id`` (names in the
metadata). Images are compact: RGB uint8, depth float16 (1 mm resolution at 1-2 m), semantics int16.

Each row holds (shapes per row; ``C`` cameras, ``V`` views):

- observation at the keyframe: ``(cameras, cam, rgb|depth|intrinsics|extrinsics)``, ``proprio``, ``ee_pose``,
  ``joint_positions``, ``instruction_id``, ``task_id``, ``variation``, ``episode_id``, ``keyframe_index``,
  ``episode_seed``, ``is_keyframe`` (False for PerAct demo-augmentation frames);
- the action label of the next keyframe: ``(action, position|quaternion|rot_bins|gripper_open|ignore_collisions)``;
- the neural-field views of that observation: ``(nerf, rgb|depth|intrinsics|extrinsics|semantic)`` and
  ``nerf_valid`` (False on augmentation frames, which have no extra views).
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import time
import zlib
from dataclasses import asdict, dataclass, field, fields
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import torch
from filelock import FileLock
from tensordict import TensorDict, TensorDictBase

from .. import keys as K
from ..keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, NERF_VALID, ROT_BINS
from .io import atomic_write_json

SCHEMA_VERSION = 1
METADATA = "metadata.json"
INSTRUCTIONS = "instructions.json"
SEMANTICS = "semantics.json"
STORAGE = "storage"

class DatasetError(RuntimeError):
    """A dataset folder is missing, incomplete, corrupted or of another schema (the message names the file)."""


def package_version() -> str:
    try:
        return version("nsactor")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
        return "unknown"


@dataclass
class DatasetSpec:
    """What a row holds. Shapes come from the env that produced the data."""

    cameras: tuple[str, ...] = ("front",)
    image_size: int = 128
    nerf_views: int = 19
    nerf_image_size: int = 128
    nerf_semantics: bool = True

    def row_template(self) -> TensorDict:
        """A zero row with every field at its stored dtype and shape."""
        H, V, Hn = self.image_size, self.nerf_views, self.nerf_image_size
        cams = {
            c: {
                K.RGB: torch.zeros(H, H, 3, dtype=torch.uint8),
                K.DEPTH: torch.zeros(H, H, dtype=torch.float16),
                K.INTRINSICS: torch.zeros(3, 3),
                K.EXTRINSICS: torch.zeros(4, 4),
            }
            for c in self.cameras
        }
        row = {
            K.CAMERAS: cams,
            K.PROPRIO: torch.zeros(4),
            K.EE_POSE: torch.zeros(7),
            K.JOINT_POSITIONS: torch.zeros(7),
            INSTRUCTION_ID: torch.zeros(1, dtype=torch.int64),
            K.TASK_ID: torch.zeros(1, dtype=torch.int64),
            K.VARIATION: torch.zeros(1, dtype=torch.int64),
            EPISODE_ID: torch.zeros(1, dtype=torch.int64),
            K.KEYFRAME_INDEX: torch.zeros(1, dtype=torch.int64),
            K.EPISODE_SEED: torch.zeros(1, dtype=torch.int64),
            IS_KEYFRAME: torch.zeros(1, dtype=torch.bool),
            K.ACTION: {
                K.POSITION: torch.zeros(3),
                K.QUATERNION: torch.zeros(4),
                ROT_BINS: torch.zeros(3, dtype=torch.int64),
                K.GRIPPER_OPEN: torch.zeros(1, dtype=torch.int64),
                K.IGNORE_COLLISIONS: torch.zeros(1, dtype=torch.int64),
            },
            NERF_VALID: torch.zeros(1, dtype=torch.bool),
        }
        if V:
            row[K.NERF] = {
                K.RGB: torch.zeros(V, Hn, Hn, 3, dtype=torch.uint8),
                K.DEPTH: torch.zeros(V, Hn, Hn, dtype=torch.float16),
                K.INTRINSICS: torch.zeros(V, 3, 3),
                K.EXTRINSICS: torch.zeros(V, 4, 4),
            }
            if self.nerf_semantics:
                row[K.NERF][K.SEMANTIC] = torch.zeros(V, Hn, Hn, dtype=torch.int16)
        return TensorDict(row, batch_size=[])

    def bytes_per_row(self) -> int:
        t = self.row_template()
        return int(sum(v.numel() * v.element_size() for v in t.values(True, True)))


@dataclass
class Episode:
    episode_id: int
    task: str
    index: int  # episode index within its task (seed = episode_seeds(seed, task, ...)[index]; variation-paired demos:
    #            [collection.paired_scene(index, ..)[0]], the scene shared by consecutive indices)
    seed: int
    variation: int
    instruction: str
    start: int  # first row
    rows: int
    keyframes: int
    source: str = "expert"  # "expert" (a demo) or "dagger" (expert-labelled states of a policy rollout)
    round: int = 0  # the DAgger round that added it


@dataclass
class Metadata:
    schema_version: int
    package_version: str
    spec: DatasetSpec
    capacity: int
    committed_rows: int = 0
    episodes: list[Episode] = field(default_factory=list)
    collection: dict = field(default_factory=dict)  # base seed, augmentation setting, camera poses
    checksums: dict = field(default_factory=dict)  # field -> crc32 of the committed rows
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%d %H:%M:%S"))

    def to_json(self) -> dict:
        # episodes hold plain scalars: a shallow copy each (asdict's deep recursion over hundreds of episodes was
        # the larger part of a commit's metadata write)
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = (asdict(v) if f.name == "spec" else [dict(vars(e)) for e in v] if f.name == "episodes"
                         else copy.deepcopy(v))
        d["spec"]["cameras"] = list(self.spec.cameras)
        d["tasks"] = sorted({e.task for e in self.episodes})
        d["demos_per_task"] = {t: sum(e.task == t for e in self.episodes) for t in d["tasks"]}
        return d

    @classmethod
    def from_json(cls, d: dict, path: Path) -> Metadata:
        try:
            spec = DatasetSpec(**{**d["spec"], "cameras": tuple(d["spec"]["cameras"])})
            episodes = [Episode(**e) for e in d["episodes"]]
            return cls(d["schema_version"], d["package_version"], spec, int(d["capacity"]), int(d["committed_rows"]),
                       episodes, d.get("collection", {}), d.get("checksums", {}), d.get("created", ""))
        except (KeyError, TypeError) as err:
            raise DatasetError(f"{path}: malformed metadata ({err!r})") from err


def _leaf_names(td: TensorDictBase) -> list[str]:
    return sorted("/".join(k) if isinstance(k, tuple) else k for k in td.keys(True, True))


def _crc(tensor: torch.Tensor, crc: int = 0) -> int:
    return zlib.crc32(tensor.contiguous().view(torch.uint8).numpy(), crc)  # the buffer itself, no bytes copy


def _key(name: str):
    parts = tuple(name.split("/"))
    return parts if len(parts) > 1 else parts[0]


class Vocabulary:
    """A growing string <-> id table persisted as a JSON list."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.items: list[str] = json.loads(self.path.read_text()) if self.path.exists() else []
        self._index = {s: i for i, s in enumerate(self.items)}
        self._saved = len(self.items) if self.path.exists() else -1

    def id(self, s: str) -> int:
        if s not in self._index:
            self._index[s] = len(self.items)
            self.items.append(s)
        return self._index[s]

    def save(self) -> None:
        """Write the table if it grew since the last save (it only ever grows, so the file is then current)."""
        if self._saved != len(self.items):
            atomic_write_json(self.path, self.items)
            self._saved = len(self.items)


def task_ids(meta: Metadata) -> dict[str, int]:
    """Task name -> the ``task_id`` its rows carry: our registry's index, or for imported tasks outside the registry
    the id recorded at import (``collection["task_ids"]``)."""
    table = dict(meta.collection.get("task_ids") or {})
    missing = sorted({e.task for e in meta.episodes} - set(table))
    if missing:
        from ..registry import task_id

        table |= {t: task_id(t) for t in missing}
    return table


def read_metadata(root: str | os.PathLike) -> Metadata:
    root = Path(root)
    path = root / METADATA
    if not path.exists():
        raise DatasetError(f"{path}: missing dataset metadata (not a dataset folder, or never committed)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: unreadable JSON ({err})") from err
    if raw.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {raw.get('schema_version')!r} does not match this code's "
                           f"{SCHEMA_VERSION}; re-collect the dataset or use a matching nsactor version")
    return Metadata.from_json(raw, path)


def open_storage(root: Path, meta: Metadata, verify: bool) -> TensorDict:
    """Memory-map the storage and check every file against the schema (size, dtype, shape) and checksums."""
    folder = root / STORAGE
    if not (folder / "meta.json").exists():
        raise DatasetError(f"{folder / 'meta.json'}: missing storage metadata")
    template = meta.spec.row_template()
    for name in _leaf_names(template):
        leaf = template.get(_key(name))
        f = folder / f"{name}.memmap"
        expected = meta.capacity * leaf.numel() * leaf.element_size()
        if not f.exists():
            raise DatasetError(f"{f}: missing storage file for field {name!r}")
        size = f.stat().st_size
        if size < expected:
            raise DatasetError(f"{f}: truncated ({size} bytes, expected {expected} for {meta.capacity} rows of "
                               f"{tuple(leaf.shape)} {leaf.dtype})")
    try:
        data = TensorDict.load_memmap(folder)
    except Exception as err:  # noqa: BLE001 - any loader failure is a corrupted dataset for the user
        raise DatasetError(f"{folder}: cannot memory-map the storage ({err!r})") from err
    for name in _leaf_names(template):
        leaf, stored = template.get(_key(name)), data.get(_key(name))
        if stored.dtype != leaf.dtype or tuple(stored.shape[1:]) != tuple(leaf.shape):
            raise DatasetError(f"{folder / (name + '.memmap')}: field {name!r} is {stored.dtype} "
                               f"{tuple(stored.shape[1:])}, the schema says {leaf.dtype} {tuple(leaf.shape)}")
    if verify and meta.committed_rows:
        rows = data[: meta.committed_rows]
        for name, crc in meta.checksums.items():
            if _crc(rows.get(_key(name))) != crc:
                raise DatasetError(f"{folder / (name + '.memmap')}: checksum mismatch in the committed rows "
                                   f"(the file was modified or corrupted)")
    return data


def writer_lock(root: str | os.PathLike) -> FileLock:
    """The lock every writer of the dataset at ``root`` holds while it writes (``<root>.lock``, beside the folder,
    which may not exist yet): two recipes started together on one folder both found it empty, both wrote into it,
    and the second one's reader saw a truncated file (measured). The second now waits, then finds the first one's
    episodes committed and adds only what is still missing."""
    lock = Path(f"{Path(root).resolve()}.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(lock)


class DemoWriter:
    """Appends complete demos to a dataset folder with the commit protocol described in the module docstring."""

    def __init__(self, root: str | os.PathLike, spec: DatasetSpec, capacity: int, collection: dict | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.instructions = Vocabulary(self.root / INSTRUCTIONS)
        self.semantics = Vocabulary(self.root / SEMANTICS)
        self._fds: dict[str, int] = {}  # storage file path -> descriptor opened for pwrite / fdatasync
        if (self.root / METADATA).exists():
            self.meta = read_metadata(self.root)
            if asdict(self.meta.spec) != asdict(spec) | {"cameras": tuple(spec.cameras)}:
                raise DatasetError(f"{self.root / METADATA}: existing dataset was collected with {self.meta.spec}, "
                                   f"this run asks for {spec}; use another folder")
            self.data = open_storage(self.root, self.meta, verify=True)
        else:
            if (self.root / STORAGE).exists():  # storage files from a run killed before its first commit
                shutil.rmtree(self.root / STORAGE)
            self.meta = Metadata(SCHEMA_VERSION, package_version(), spec, int(capacity), collection=collection or {})
            self.data = self._create_storage(self.root / STORAGE, int(capacity))
        self._template = self.meta.spec.row_template()  # keys and dtypes of a row (read only)
        self._names = _leaf_names(self._template)
        if capacity > self.meta.capacity:
            self._grow(capacity)
        if collection:
            self.meta.collection.update(collection)

    # ---------------------------------------------------------------------------------------
    def committed(self) -> dict[str, set[int]]:
        out: dict[str, set[int]] = {}
        for e in self.meta.episodes:
            out.setdefault(e.task, set()).add(e.index)
        return out

    def _create_storage(self, folder: Path, capacity: int) -> TensorDict:
        """Empty memory-mapped files for ``capacity`` rows (sparse: nothing is written until rows are)."""
        return self.meta.spec.row_template().expand(capacity).memmap_like(prefix=folder)

    def _grow(self, capacity: int) -> None:
        """Copy the committed rows into a larger storage and swap it in (atomic at the folder rename)."""
        tmp = self.root / (STORAGE + ".grow")
        if tmp.exists():
            shutil.rmtree(tmp)
        new = self._create_storage(tmp, capacity)
        n = self.meta.committed_rows
        for name in self._names:  # the committed rows, on disk before the swap
            self._pwrite(new, name, self.data.get(_key(name))[:n], 0)
        self._flush()
        self.close()  # the descriptors point at files about to be renamed or removed
        old = self.root / (STORAGE + ".old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(self.root / STORAGE, old)
        os.replace(tmp, self.root / STORAGE)
        shutil.rmtree(old)
        self.data = TensorDict.load_memmap(self.root / STORAGE)
        self.meta.capacity = int(capacity)
        self._commit_metadata()

    def add_demo(self, rows: TensorDictBase, task: str, index: int, seed: int, variation: int,
                 instruction: str, semantic_labels: list[str], source: str = "expert", round: int = 0) -> Episode:
        """Write one complete demo (rows in order) and commit it."""
        n = rows.batch_size[0]
        start = self.meta.committed_rows
        if start + n > self.meta.capacity:
            self._grow(max(2 * self.meta.capacity, start + n))
        # a new structure over the caller's tensors (no copy): keys set below do not reach the caller's rows, and
        # no tensor is written in place (the storage write copies)
        rows = rows.apply(lambda x: x)
        iid = self.instructions.id(instruction)
        rows[INSTRUCTION_ID] = torch.full((n, 1), iid, dtype=torch.int64)
        episode_id = len(self.meta.episodes)
        rows[EPISODE_ID] = torch.full((n, 1), episode_id, dtype=torch.int64)
        if K.NERF in rows.keys() and K.SEMANTIC in rows[K.NERF].keys():
            # task-local label ids (-1 = background) -> this dataset's vocabulary ids; -1 indexes the appended -1
            lut = np.array([self.semantics.id(s) for s in semantic_labels] + [-1], dtype=np.int16)
            sem = rows[K.NERF, K.SEMANTIC].numpy()
            if sem.size and not -1 <= int(sem.min()) <= int(sem.max()) < len(semantic_labels):
                raise ValueError(f"semantic ids of the {task} demo span [{int(sem.min())}, {int(sem.max())}], "
                                 f"expected [-1, {len(semantic_labels) - 1}] for its {len(semantic_labels)} labels")
            rows[K.NERF, K.SEMANTIC] = torch.from_numpy(lut[sem])
        rows = rows.select(*self._template.keys(True, True), strict=True)
        for name in self._names:
            src = rows.get(_key(name)).to(self._template.get(_key(name)).dtype).contiguous()
            self._pwrite(self.data, name, src, start)
            self.meta.checksums[name] = _crc(src, self.meta.checksums.get(name, 0))
        ep = Episode(episode_id, task, int(index), int(seed), int(variation), instruction, start, n,
                     int(rows[IS_KEYFRAME].sum()), str(source), int(round))
        self.meta.episodes.append(ep)
        self.meta.committed_rows = start + n
        # vocabularies first: a committed row never points at an id missing from them
        self.instructions.save()
        self.semantics.save()
        self._commit_metadata()
        return ep

    def _pwrite(self, storage: TensorDict, name: str, src: torch.Tensor, start: int) -> None:
        """Write ``src`` as rows ``start..`` of field ``name`` of ``storage`` with pwrite(2). The memory-mapped view
        sees them at once (one page cache); unlike a copy through the mapping, whole pages written by a system call
        are not zero-filled first and take no page fault each (measured: the slice copy cost the driver about 50 ms
        per 11 MB demo)."""
        if src.numel() == 0:  # e.g. growing a storage before its first commit
            return
        path = storage.get(_key(name)).filename
        fd = self._fds.get(path)
        if fd is None:
            fd = self._fds[path] = os.open(path, os.O_RDWR)
        buf = memoryview(src.view(torch.uint8).numpy()).cast("B")
        offset = start * (buf.nbytes // max(src.shape[0], 1))
        while buf.nbytes:
            k = os.pwrite(fd, buf, offset)
            buf, offset = buf[k:], offset + k

    def close(self) -> None:
        """Close the storage files opened for writing (committed data is already flushed)."""
        for fd in self._fds.values():
            os.close(fd)
        self._fds = {}

    def __del__(self):
        if hasattr(self, "_fds"):
            self.close()

    def _commit_metadata(self) -> None:
        self._flush()
        atomic_write_json(self.root / METADATA, self.meta.to_json())

    def _flush(self) -> None:
        """Every row written so far on disk (all of them go through the descriptors of ``_pwrite``)."""
        for fd in self._fds.values():
            os.fdatasync(fd)
