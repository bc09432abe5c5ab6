"""The RLBench / PerAct on-disk demo format, read and written without RLBench, PyRep or CoppeliaSim.

Written from ``../shared/reference/rlbench-format.md`` (the format as RLBench's dataset generator writes it and
PerAct, GNFactor and RVT read it); no RLBench code is used. One episode folder holds::

    low_dim_obs.pkl              a pickled rlbench.demo.Demo of rlbench.backend.observation.Observation (no images)
    variation_descriptions.pkl   list[str], the variation's instructions
    variation_number.pkl         int (PerAct's fork; upstream RLBench keeps the variation in the folder name)
    <camera>_rgb/<i>.png         uint8 RGB, row 0 at the top
    <camera>_depth/<i>.png       24-bit fixed point in RGB (R high byte), normalised between that frame's near/far
    <camera>_mask/<i>.png        object handles (optional; not read)

Layouts found under ``<root>/<task>/``: ``all_variations/episodes/episode<N>`` (PerAct) and
``variation<V>/episodes/episode<N>`` (upstream RLBench, 3D Diffuser Actor's symlinked test set).

Pickles are loaded with a restricted unpickler: the two RLBench class names map to the plain stand-ins below
(pickle fills their ``__dict__``; ``__init__`` never runs), the numpy names of an array are allowed, and every other
global is refused with a :class:`DatasetError` naming it, so no code from a dataset file ever runs.

Camera convention: RLBench stores camera-to-world extrinsics and intrinsics with *negative* focal lengths
(``x_c = (u - cx) z / fx`` with ``u`` the integer column) and planar depth. This project uses OpenCV axes with
positive focal lengths and pixel centres at ``u + 0.5`` (``nsactor.envs.sim.rendering.depth_to_points``). The
conversions below flip the camera x/y axes with the focal signs and shift the principal point by half a pixel, so
both conventions give the same world points.
"""

from __future__ import annotations

import codecs
import contextlib
import importlib
import importlib.util
import io
import multiprocessing
import os
import pickle
import re
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from .storage import DatasetError

RLBENCH_CAMERAS = ("left_shoulder", "right_shoulder", "overhead", "wrist", "front")  # RLBench's five
EPISODES_FOLDER = "episodes"
ALL_VARIATIONS = "all_variations"
LOW_DIM_PICKLE = "low_dim_obs.pkl"
VARIATION_DESCRIPTIONS = "variation_descriptions.pkl"
VARIATION_NUMBER = "variation_number.pkl"
DEPTH_SCALE = 2**24 - 1  # RLBench's DEPTH_SCALE (its image_to_float_array defaults to 256000: never use that)
PICKLE_PROTOCOL = 4  # what the public PerAct data use
ACTION_MISC_KEY = "nsactor_action"  # our exports: the commanded keyframe, [x y z qx qy qz qw gripper ignore_coll.]

_EPISODE_RE = re.compile(r"^episode(\d+)$")
_VARIATION_RE = re.compile(r"^variation(\d+)$")


# --------------------------------------------------------------------------------------------
# pickles
# --------------------------------------------------------------------------------------------
class Observation:
    """Stand-in for ``rlbench.backend.observation.Observation``: only the attributes the pickle sets."""

    def __repr__(self) -> str:
        return f"Observation({sorted(vars(self))})"


class Demo:
    """Stand-in for ``rlbench.demo.Demo``: ``_observations`` (a list of :class:`Observation`), ``random_seed``."""

    def __init__(self, observations=None, random_seed=None, variation_number: int = 0):
        self._observations = list(observations or [])
        self.random_seed = random_seed
        self.variation_number = variation_number

    def __len__(self) -> int:
        return len(self._observations)

    def __getitem__(self, i):
        return self._observations[i]

    def __iter__(self):
        return iter(self._observations)


_STAND_INS = {("rlbench.demo", "Demo"): Demo, ("rlbench.backend.observation", "Observation"): Observation}
# the array-reconstruction names numpy 1 and 2 write (protocols 2-5, scalars); rlbench-format.md section 3.4
_NUMPY_NAMES = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
                ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
                ("numpy._core.multiarray", "scalar"), ("numpy.core.numeric", "_frombuffer"),
                ("numpy._core.numeric", "_frombuffer")}
_LEGACY_WRITE_NAMES = {"_reconstruct": "numpy.core.multiarray"}  # the names the public files reference


def _numpy_global(module: str, name: str):
    # numpy >= 2 keeps numpy.core only as a shim; resolve either spelling to the installed module directly
    has_new = importlib.util.find_spec("numpy._core") is not None
    if has_new and module.startswith("numpy.core"):
        module = "numpy._core" + module[len("numpy.core"):]
    elif not has_new and module.startswith("numpy._core"):
        module = "numpy.core" + module[len("numpy._core"):]
    return getattr(importlib.import_module(module), name)


class _RefusedGlobal(pickle.UnpicklingError):
    def __init__(self, name: str):
        super().__init__(name)
        self.name = name


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _STAND_INS:
            return _STAND_INS[module, name]
        if (module, name) in _NUMPY_NAMES:
            return _numpy_global(module, name)
        if (module, name) == ("_codecs", "encode"):  # protocol 2 bytes
            return codecs.encode
        raise _RefusedGlobal(f"{module}.{name}")


def load_pickle(path: str | os.PathLike):
    """Unpickle an RLBench dataset file with the restricted unpickler; any failure is a :class:`DatasetError`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing file (expected a pickle written by RLBench's dataset generator)")
    try:
        with open(path, "rb") as f:
            return _RestrictedUnpickler(f).load()
    except _RefusedGlobal as err:
        raise DatasetError(f"{path}: refused pickle global {err.name!r} (only rlbench.demo.Demo, "
                           f"rlbench.backend.observation.Observation and numpy's array names are allowed; nothing "
                           f"from the file was run)") from None
    except Exception as err:  # noqa: BLE001 - truncated, tampered or foreign bytes: a bad dataset file
        raise DatasetError(f"{path}: cannot unpickle ({type(err).__name__}: {err}); the file is truncated, "
                           f"tampered with or not an RLBench pickle") from err


class _RLBenchPickler(pickle._Pickler):
    """Writes our stand-ins under RLBench's class names (and numpy's array name under its legacy module, as the
    public files do), so RLBench's own loader and :func:`load_pickle` both read the file. The pure-Python pickler is
    used because it lets ``save_global`` be overridden; an episode's pickle is a few hundred kB."""

    _names = {id(Demo): ("rlbench.demo", "Demo"), id(Observation): ("rlbench.backend.observation", "Observation")}

    def save_global(self, obj, name=None):
        alias = self._names.get(id(obj))
        if alias is None and getattr(obj, "__name__", None) in _LEGACY_WRITE_NAMES and \
                obj is _numpy_global("numpy.core.multiarray", obj.__name__):
            alias = (_LEGACY_WRITE_NAMES[obj.__name__], obj.__name__)
        if alias is None:
            return super().save_global(obj, name)
        self.save(alias[0])
        self.save(alias[1])
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)


def dump_pickle(obj) -> bytes:
    buf = io.BytesIO()
    _RLBenchPickler(buf, protocol=PICKLE_PROTOCOL).dump(obj)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# pixels and cameras
# --------------------------------------------------------------------------------------------
def encode_depth(depth_m: np.ndarray, near: float, far: float) -> np.ndarray:
    """Planar depth in metres -> RLBench's 24-bit packed RGB (uint8 [H, W, 3], R the high byte)."""
    d = (np.asarray(depth_m, dtype=np.float64) - near) / (far - near)
    v = np.clip(np.floor(d * DEPTH_SCALE + 0.5), 0, DEPTH_SCALE).astype(np.int64)
    return np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], axis=-1).astype(np.uint8)


def decode_depth(rgb: np.ndarray, near: float, far: float) -> np.ndarray:
    """RLBench's 24-bit packed depth (uint8 [H, W, 3]) -> planar depth in metres (float64 [H, W])."""
    x = np.asarray(rgb).astype(np.int64)  # the sum overflows uint8/uint16
    d = (x[..., 0] * 65536 + x[..., 1] * 256 + x[..., 2]) / DEPTH_SCALE
    return near + d * (far - near)


def rlbench_to_opencv(extrinsics: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RLBench camera (camera-to-world, focal lengths usually negative, integer pixel coordinates) -> ours (OpenCV
    axes, positive focal lengths, pixel centres at +0.5)."""
    E, Kr = np.asarray(extrinsics, np.float64), np.asarray(intrinsics, np.float64)
    s = np.sign([Kr[0, 0], Kr[1, 1]])
    E_cv = E.copy()
    E_cv[:3, :3] = E[:3, :3] @ np.diag([s[0], s[1], 1.0])
    K_cv = Kr.copy()
    K_cv[0, 0], K_cv[1, 1] = abs(Kr[0, 0]), abs(Kr[1, 1])
    K_cv[0, 2], K_cv[1, 2] = Kr[0, 2] + 0.5, Kr[1, 2] + 0.5
    return E_cv, K_cv


def opencv_to_rlbench(extrinsics: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`rlbench_to_opencv`, writing RLBench's negative focal lengths."""
    E, Kc = np.asarray(extrinsics, np.float64), np.asarray(intrinsics, np.float64)
    E_r = E.copy()
    E_r[:3, :3] = E[:3, :3] @ np.diag([-1.0, -1.0, 1.0])
    K_r = Kc.copy()
    K_r[0, 0], K_r[1, 1] = -abs(Kc[0, 0]), -abs(Kc[1, 1])
    K_r[0, 2], K_r[1, 2] = Kc[0, 2] - 0.5, Kc[1, 2] - 0.5
    return E_r, K_r


def pointcloud_rlbench(depth_m: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """World points [H, W, 3] of an RLBench depth image with RLBench's own camera model (PyRep's
    ``pointcloud_from_depth_and_camera_params`` in closed form): ``R [(u - cx) z / fx, (v - cy) z / fy, z] + C``."""
    z = np.asarray(depth_m, np.float64)
    h, w = z.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    Kr, E = np.asarray(intrinsics, np.float64), np.asarray(extrinsics, np.float64)
    cam = np.stack([(u - Kr[0, 2]) * z / Kr[0, 0], (v - Kr[1, 2]) * z / Kr[1, 1], z], -1)
    return cam @ E[:3, :3].T + E[:3, 3]


def _read_png(path: Path, what: str) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            mode, img = im.mode, np.asarray(im)
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing {what} PNG") from None
    except Exception as err:  # noqa: BLE001 - a truncated or non-PNG file
        raise DatasetError(f"{path}: unreadable {what} PNG ({type(err).__name__}: {err})") from err
    if mode != "RGB":
        raise DatasetError(f"{path}: {what} PNG has mode {mode!r}, expected 'RGB' (8-bit x 3"
                           + (", 24-bit packed depth)" if what == "depth" else ")"))
    return img


def write_png(path: Path, rgb: np.ndarray) -> None:
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), mode="RGB").save(path, compress_level=1)


# --------------------------------------------------------------------------------------------
# episodes
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lives: ``task``, its number in its folder, and the variation folder (None for PerAct's
    ``all_variations`` layout, where the variation is in ``variation_number.pkl``)."""

    task: str
    number: int
    path: Path
    variation_folder: int | None = None

    @property
    def name(self) -> str:
        v = ALL_VARIATIONS if self.variation_folder is None else f"variation{self.variation_folder}"
        return f"{self.task}/{v}/{EPISODES_FOLDER}/episode{self.number}"


def _numbered(folder: Path, pattern: re.Pattern) -> list[tuple[int, Path]]:
    """Entries of ``folder`` matching ``pattern`` (directories, symlinks followed), in natural order; junk such as
    ``.DS_Store`` is ignored."""
    out = []
    for p in folder.iterdir():
        m = pattern.match(p.name)
        if m and p.is_dir():
            out.append((int(m.group(1)), p))
    return sorted(out)


def find_episodes(src: str | os.PathLike, tasks: list[str] | None = None) -> list[EpisodeRef]:
    """Every episode under ``src`` (a folder of task folders), task by task in ``tasks`` order (default: every task
    folder, sorted), episodes in natural order (``episode10`` after ``episode9``)."""
    src = Path(src)
    if not src.is_dir():
        raise DatasetError(f"{src}: not a folder (expected RLBench data: <src>/<task>/all_variations/episodes/...)")
    if tasks is None:
        tasks = sorted(p.name for p in src.iterdir() if p.is_dir() and (
            (p / ALL_VARIATIONS).is_dir() or _numbered(p, _VARIATION_RE)))
        if not tasks:
            raise DatasetError(f"{src}: no task folders with {ALL_VARIATIONS}/ or variation<V>/ inside")
    refs: list[EpisodeRef] = []
    for task in tasks:
        folder = src / task
        if not folder.is_dir():
            raise DatasetError(f"{folder}: missing task folder (tasks found: "
                               f"{sorted(p.name for p in src.iterdir() if p.is_dir())})")
        if (folder / ALL_VARIATIONS / EPISODES_FOLDER).is_dir():
            refs += [EpisodeRef(task, n, p) for n, p in _numbered(folder / ALL_VARIATIONS / EPISODES_FOLDER,
                                                                  _EPISODE_RE)]
        else:
            for v, vp in _numbered(folder, _VARIATION_RE):
                if (vp / EPISODES_FOLDER).is_dir():
                    refs += [EpisodeRef(task, n, p, v) for n, p in _numbered(vp / EPISODES_FOLDER, _EPISODE_RE)]
    return refs


@dataclass
class RLBenchEpisode:
    """One episode's low-dimensional data (``[T, ...]`` arrays), cameras and instructions; images on demand."""

    ref: EpisodeRef
    variation: int
    descriptions: list[str]
    cameras: tuple[str, ...]
    joint_velocities: np.ndarray  # [T, 7]
    joint_positions: np.ndarray  # [T, 7]
    gripper_open: np.ndarray  # [T] 0/1
    gripper_pose: np.ndarray  # [T, 7] xyz + quaternion xyzw (as stored: sign not canonical)
    gripper_joint_positions: np.ndarray  # [T, 2]
    ignore_collisions: np.ndarray  # [T] 0/1 (0 where the field is absent: upstream RLBench)
    has_ignore_collisions: bool
    misc: list[dict]
    actions: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> our commanded keyframe (our exports)

    def __len__(self) -> int:
        return len(self.gripper_open)

    def camera(self, cam: str, i: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """``(extrinsics, intrinsics)`` of camera ``cam`` at frame ``i`` in RLBench's convention, and near/far."""
        m = self.misc[i]
        return (np.asarray(m[f"{cam}_camera_extrinsics"], np.float64),
                np.asarray(m[f"{cam}_camera_intrinsics"], np.float64),
                float(m[f"{cam}_camera_near"]), float(m[f"{cam}_camera_far"]))

    def rgb(self, cam: str, i: int) -> np.ndarray:
        return _read_png(self.ref.path / f"{cam}_rgb" / f"{i}.png", "rgb")

    def depth(self, cam: str, i: int) -> np.ndarray:
        """Planar depth in metres (float64 [H, W]) decoded with frame ``i``'s near/far."""
        _, _, near, far = self.camera(cam, i)
        return decode_depth(_read_png(self.ref.path / f"{cam}_depth" / f"{i}.png", "depth"), near, far)


def _attr(obs: Observation, name: str, shape: tuple, path: Path, i: int) -> np.ndarray:
    if not hasattr(obs, name):
        raise DatasetError(f"{path}: observation {i} has no {name!r} (not an RLBench Observation?)")
    x = np.asarray(getattr(obs, name))
    if x.dtype == object or not np.issubdtype(x.dtype, np.number) or x.shape != shape:
        raise DatasetError(f"{path}: observation {i} field {name!r} is {x.dtype} {x.shape}, expected a number "
                           f"array of shape {shape}")
    return x.astype(np.float64)


def _check_pngs(folder: Path, count: int) -> None:
    if not folder.is_dir():
        raise DatasetError(f"{folder}: missing image folder (expected {count} PNGs 0.png .. {count - 1}.png)")
    names = {p.name for p in folder.iterdir() if not p.name.startswith(".")}
    expected = {f"{i}.png" for i in range(count)}
    missing, extra = sorted(expected - names, key=len), sorted(names - expected)
    if missing:
        raise DatasetError(f"{folder / missing[0]}: missing PNG ({len(missing)} of the {count} frames of "
                           f"low_dim_obs.pkl have no image)")
    if extra:
        raise DatasetError(f"{folder / extra[0]}: extra file ({len(extra)} files beyond the {count} frames of "
                           f"low_dim_obs.pkl: {extra[:3]})")


def read_episode(ref: EpisodeRef, cameras: tuple[str, ...] = ("front",)) -> RLBenchEpisode:
    """Load and check one episode: the pickle, its variation and descriptions, and the image folders of
    ``cameras`` (one PNG per frame; pixels are decoded on demand). Bad input raises :class:`DatasetError` naming
    the episode's file and what was expected."""
    path = ref.path
    demo = load_pickle(path / LOW_DIM_PICKLE)
    obs = getattr(demo, "_observations", None)
    if not isinstance(demo, Demo) or not isinstance(obs, list) or not all(isinstance(o, Observation) for o in obs):
        raise DatasetError(f"{path / LOW_DIM_PICKLE}: holds a {type(demo).__name__}, expected rlbench.demo.Demo "
                           f"with a list of Observations")
    T = len(obs)
    if T < 2:
        raise DatasetError(f"{path / LOW_DIM_PICKLE}: {T} observation(s), expected at least 2")
    if (path / VARIATION_NUMBER).exists():
        variation = load_pickle(path / VARIATION_NUMBER)
        if isinstance(variation, bool) or not isinstance(variation, (int, np.integer)) or variation < 0:
            raise DatasetError(f"{path / VARIATION_NUMBER}: holds {variation!r}, expected an int >= 0")
        variation = int(variation)
    elif ref.variation_folder is not None:
        variation = ref.variation_folder  # upstream RLBench: no per-episode file (Demo.variation_number is 0)
    else:
        raise DatasetError(f"{path / VARIATION_NUMBER}: missing (the all_variations layout stores the variation "
                           f"there)")
    desc_path = path / VARIATION_DESCRIPTIONS
    if not desc_path.exists() and ref.variation_folder is not None:
        desc_path = path.parent.parent / VARIATION_DESCRIPTIONS
    if not desc_path.exists():
        raise DatasetError(f"{path / VARIATION_DESCRIPTIONS}: missing: the episode has no descriptions (looked "
                           f"in the episode folder" + (" and its variation folder)" if ref.variation_folder
                                                        is not None else ")"))
    descriptions = load_pickle(desc_path)
    if not isinstance(descriptions, list) or not descriptions or not all(
            isinstance(s, str) and s.strip() for s in descriptions):
        raise DatasetError(f"{desc_path}: holds {descriptions!r:.80}, expected a non-empty list of instructions")
    p = path / LOW_DIM_PICKLE
    misc = []
    for i, o in enumerate(obs):
        m = getattr(o, "misc", None)
        if not isinstance(m, dict):
            raise DatasetError(f"{p}: observation {i} has no misc dict (camera parameters)")
        for cam in cameras:
            for k, shape in (("extrinsics", (4, 4)), ("intrinsics", (3, 3)), ("near", ()), ("far", ())):
                key = f"{cam}_camera_{k}"
                x = np.asarray(m.get(key, np.nan))
                if x.shape != shape or x.dtype == object or not np.all(np.isfinite(x.astype(np.float64))):
                    raise DatasetError(f"{p}: observation {i} misc[{key!r}] is {m.get(key)!r:.60}, expected a "
                                       f"finite {shape} array")
        misc.append(m)
    grip = np.array([float(_attr(o, "gripper_open", (), p, i)) for i, o in enumerate(obs)])
    if not np.isin(grip, (0.0, 1.0)).all():
        raise DatasetError(f"{p}: gripper_open takes values {sorted(set(grip.tolist()))[:5]}, expected 0.0 / 1.0")
    has_ic = all(hasattr(o, "ignore_collisions") for o in obs)
    ic = np.array([float(_attr(o, "ignore_collisions", (), p, i)) for i, o in enumerate(obs)]) if has_ic \
        else np.zeros(T)
    actions = {}
    for i, m in enumerate(misc):
        if ACTION_MISC_KEY in m:
            a = np.asarray(m[ACTION_MISC_KEY], np.float64)
            if a.shape != (9,) or not np.all(np.isfinite(a)):
                raise DatasetError(f"{p}: observation {i} misc[{ACTION_MISC_KEY!r}] has shape {a.shape}, expected "
                                   f"9 finite values")
            actions[i] = a
    for cam in cameras:
        for kind in ("rgb", "depth"):
            _check_pngs(path / f"{cam}_{kind}", T)
    return RLBenchEpisode(
        ref=ref, variation=variation, descriptions=list(descriptions), cameras=tuple(cameras),
        joint_velocities=np.stack([_attr(o, "joint_velocities", (7,), p, i) for i, o in enumerate(obs)]),
        joint_positions=np.stack([_attr(o, "joint_positions", (7,), p, i) for i, o in enumerate(obs)]),
        gripper_open=grip,
        gripper_pose=np.stack([_attr(o, "gripper_pose", (7,), p, i) for i, o in enumerate(obs)]),
        gripper_joint_positions=np.stack([_attr(o, "gripper_joint_positions", (2,), p, i)
                                          for i, o in enumerate(obs)]),
        ignore_collisions=ic, has_ignore_collisions=has_ic, misc=misc, actions=actions)


def write_episode(path: str | os.PathLike, demo: Demo, descriptions: list[str], variation: int,
                  images: dict[str, tuple[list[np.ndarray], list[np.ndarray]]]) -> None:
    """Write one episode folder atomically: everything goes to ``<path>.tmp`` first, which is then renamed, so an
    interrupted export never leaves a half-written episode. ``images[cam] = (rgb frames, packed depth frames)``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    (tmp / LOW_DIM_PICKLE).write_bytes(dump_pickle(demo))
    (tmp / VARIATION_DESCRIPTIONS).write_bytes(dump_pickle(list(descriptions)))
    (tmp / VARIATION_NUMBER).write_bytes(dump_pickle(int(variation)))
    for cam, (rgbs, depths) in images.items():
        if len(rgbs) != len(demo) or len(depths) != len(demo):
            raise ValueError(f"camera {cam!r}: {len(rgbs)} rgb and {len(depths)} depth frames for {len(demo)} "
                             f"observations")
        for kind, frames in (("rgb", rgbs), ("depth", depths)):
            (tmp / f"{cam}_{kind}").mkdir()
            for i, img in enumerate(frames):
                write_png(tmp / f"{cam}_{kind}" / f"{i}.png", img)
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)


@contextlib.contextmanager
def ordered_results(fn, jobs: list, workers: int, start_method: str):
    """``fn`` over ``jobs``, results in job order: in ``workers`` processes started with ``start_method``, or in
    this process for one worker or one job (the import and the export)."""
    pool = None
    try:
        if workers > 1 and len(jobs) > 1:
            pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context(start_method))
            yield pool.map(fn, jobs, chunksize=1)
        else:
            yield map(fn, jobs)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
