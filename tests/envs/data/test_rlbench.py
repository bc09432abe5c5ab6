"""RLBench / PerAct-format data: the restricted unpickler, pixel and camera conventions, PerAct's keyframe heuristic,
our demos -> export -> import round trip, bad input, layouts, and the imported dataset feeding the loss."""

import io
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from nsactor.envs import registered_tasks
from nsactor.envs.data import CollectionConfig, DatasetError, collect_demos, load_demos, read_metadata
from nsactor.envs.data.keyframes import discover_keyframes
from nsactor.envs.data.rlbench import (
    LOW_DIM_PICKLE,
    RLBENCH_CAMERAS,
    VARIATION_DESCRIPTIONS,
    VARIATION_NUMBER,
    decode_depth,
    dump_pickle,
    encode_depth,
    find_episodes,
    load_pickle,
    opencv_to_rlbench,
    pointcloud_rlbench,
    read_episode,
    rlbench_to_opencv,
)
from nsactor.envs.data.rlbench_export import ExportConfig, export_rlbench
from nsactor.envs.data.rlbench_import import ImportConfig, import_rlbench
from nsactor.envs.sim.arena import camera_planes
from nsactor.envs.sim.rendering import depth_to_points
from PIL import Image

ROOT = Path(__file__).resolve().parents[3]
FAST_TASKS = ["slide_block_to_color_target", "phone_on_base"]


# --------------------------------------------------------------------------------------------
# PerAct's keyframe heuristic, quirks included (expected values worked out by hand from its rules)
# --------------------------------------------------------------------------------------------
def _moving(T):
    return np.ones((T, 7))


def test_heuristic_stop_at_frame_1_depends_on_the_episode_end_through_negative_indices():
    vel = _moving(10)
    vel[1] = 0.0
    # frame 1 compares open[-1] (the last frame) with open[0]: the episode ends open, so frame 1 is a stop
    assert discover_keyframes(vel, [1] * 10) == [1, 9]
    # the same frames ending closed: open[-1] != open[0], no stop at 1; the gripper change at 7 and the end remain
    assert discover_keyframes(vel, [1] * 7 + [0] * 3) == [7, 9]


def test_heuristic_stop_at_frame_0_is_no_keyframe_but_blocks_stops_for_four_frames():
    vel = _moving(12)
    vel[3] = 0.0
    assert discover_keyframes(vel, [1] * 12) == [3, 11]
    vel[0] = 0.0  # a "stop" at 0 (never a keyframe) sets the buffer: the stop at 3 is suppressed
    assert discover_keyframes(vel, [1] * 12) == [11]
    vel_late = _moving(12)
    vel_late[0] = vel_late[5] = 0.0  # the buffer has run out by frame 5
    assert discover_keyframes(vel_late, [1] * 12) == [5, 11]


def test_heuristic_stop_buffer_second_to_last_frame_and_last_two_keyframes():
    vel = _moving(16)
    vel[4:9] = 0.0  # a long stop: one keyframe at 4, frames 5-8 fall in the buffer, a new stop is possible at 9
    vel[9] = 0.0
    assert discover_keyframes(vel, [1] * 16) == [4, 9, 15]
    vel = _moving(10)
    vel[8] = 0.0  # T - 2 is never a stop
    assert discover_keyframes(vel, [1] * 10) == [9]
    vel[7] = 0.0  # T - 3 is one
    assert discover_keyframes(vel, [1] * 10) == [7, 9]
    # the gripper closes at T - 2: keyframes [8, 9] are adjacent, the second-to-last is dropped
    assert discover_keyframes(_moving(10), [1] * 8 + [0] * 2) == [9]
    # a stop needs the gripper steady over i-2 .. i+1: no stop right before or after a change
    vel = _moving(12)
    vel[5] = vel[7] = 0.0
    assert discover_keyframes(vel, [1] * 6 + [0] * 6) == [6, 11]
    vel = _moving(8)
    vel[3] = np.nan  # NaN velocities are not small
    assert discover_keyframes(vel, [1] * 8) == [7]


# --------------------------------------------------------------------------------------------
# pickles, pixels, cameras
# --------------------------------------------------------------------------------------------
class _Evil:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return os.system, (f"touch {self.path}",)


def test_malicious_pickle_is_refused_without_running_anything(tmp_path):
    sentinel = tmp_path / "pwned"
    for name, payload in [("system", _Evil(sentinel)), ("eval", None)]:
        f = tmp_path / f"{name}.pkl"
        if payload is None:  # a hand-written GLOBAL of builtins.eval
            f.write_bytes(b"cbuiltins\neval\n(S'__import__(\"os\").system(\"touch " + str(sentinel).encode()
                          + b"\")'\ntR.")
        else:
            f.write_bytes(pickle.dumps(payload))
        with pytest.raises(DatasetError, match=r"refused pickle global '(posix|os|builtins)\.(system|eval)'"):
            load_pickle(f)
    assert not sentinel.exists()


def test_pickles_we_write_name_exactly_the_public_files_globals(tmp_path):
    from nsactor.envs.data.rlbench import Demo, Observation, _RestrictedUnpickler

    o = Observation()
    o.gripper_pose, o.ignore_collisions, o.gripper_open, o.misc = np.arange(7.0), np.array(1.0), 1.0, {"a": 0.5}
    data = dump_pickle(Demo([o, o]))
    names = set()

    class Recording(_RestrictedUnpickler):
        def find_class(self, module, name):
            names.add(f"{module}.{name}")
            return super().find_class(module, name)

    Recording(io.BytesIO(data)).load()
    # the five names of PerAct's data (rlbench-format.md section 3.4)
    assert names == {"rlbench.demo.Demo", "rlbench.backend.observation.Observation",
                     "numpy.core.multiarray._reconstruct", "numpy.ndarray", "numpy.dtype"}
    f = tmp_path / "x.pkl"
    f.write_bytes(data)
    back = load_pickle(f)
    assert len(back) == 2 and back[0] is back[1] and np.array_equal(back[1].gripper_pose, np.arange(7.0))
    for cut in (len(data) // 2, len(data) - 1):  # truncated
        f.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="cannot unpickle"):
            load_pickle(f)


def test_depth_packing_and_camera_conventions_give_the_same_points():
    rng = np.random.default_rng(0)
    near, far = 0.01, 4.5
    depth = rng.uniform(0.3, 3.0, (16, 16))
    packed = encode_depth(depth, near, far)
    assert packed.dtype == np.uint8 and packed.shape == (16, 16, 3)
    assert np.abs(decode_depth(packed, near, far) - depth).max() <= (far - near) / (2**24 - 1)
    assert np.array_equal(encode_depth(decode_depth(packed, near, far), near, far), packed)
    # RLBench's front camera (rlbench-format.md section 3.3): negative focal lengths, integer pixel coordinates
    E = np.eye(4)
    E[:3, :3] = [[0, -0.4226, -0.9063], [-1, 0, 0], [0, 0.9063, -0.4226]]
    E[:3, 3] = [1.35, 0.0, 1.58]
    Kr = np.array([[-21.98, 0, 8], [0, -21.98, 8], [0, 0, 1]])
    E_cv, K_cv = rlbench_to_opencv(E, Kr)
    assert K_cv[0, 0] > 0 and np.allclose(np.linalg.det(E_cv[:3, :3]), np.linalg.det(E[:3, :3]))
    ours = depth_to_points(depth.astype(np.float32), K_cv.astype(np.float32), E_cv.astype(np.float32))
    assert np.abs(ours - pointcloud_rlbench(depth, E, Kr)).max() < 1e-5
    E_back, K_back = opencv_to_rlbench(E_cv, K_cv)
    assert np.allclose(E_back, E) and np.allclose(K_back, Kr)


# --------------------------------------------------------------------------------------------
# round trip: our demos -> export -> import
# --------------------------------------------------------------------------------------------
def _roundtrip(tmp: Path, tasks: list[str], cameras=("front",), workers: int = 1):
    ours = tmp / "ours"
    collect_demos(CollectionConfig(tasks=tasks, demos_per_task=1, out=str(ours), workers=1, nerf_views=0,
                                   image_size=64, progress=False))
    exported = export_rlbench(ExportConfig(src=str(ours), out=str(tmp / "rlb"), cameras=cameras, progress=False))
    imported = import_rlbench(ImportConfig(src=str(tmp / "rlb"), out=str(tmp / "imp"), progress=False,
                                           workers=workers))
    return ours, exported, imported


def _assert_same(ours: Path, imp: Path, exported: dict, imported: dict):
    assert [e["keyframes"] for e in exported["episodes"]] == [e["keyframes"] for e in imported["episodes"]]
    assert not imported["skipped"]
    a, b = load_demos(ours, keyframes_only=True), load_demos(imp)
    ma, mb = read_metadata(ours), read_metadata(imp)
    order = {e.task: e for e in mb.episodes}
    for ea in ma.episodes:
        eb = order[ea.task]
        ra = a.data[ea.start: ea.start + ea.rows]
        rb = b.data[eb.start: eb.start + eb.rows]
        assert ea.rows == eb.rows and ea.variation == eb.variation and ea.instruction == eb.instruction
        assert (ra["action", "position"] - rb["action", "position"]).abs().max() <= 1e-6
        for f in ("rot_bins", "gripper_open", "ignore_collisions"):
            assert torch.equal(ra["action", f], rb["action", f]), (ea.task, f)
        for f in ("proprio", "ee_pose", "joint_positions"):
            assert (ra[f] - rb[f]).abs().max() <= 1e-5, (ea.task, f)
        for cam in ma.spec.cameras:
            assert torch.equal(ra["cameras", cam, "rgb"], rb["cameras", cam, "rgb"])
            pa, pb = (depth_to_points(r["cameras", cam, "depth"].float().numpy(),
                                      r["cameras", cam, "intrinsics"].numpy(), r["cameras", cam, "extrinsics"].numpy())
                      for r in (ra, rb))
            # RLBench stores depth between the camera's near and far planes: pixels beyond far come back at far
            near = ra["cameras", cam, "depth"].float().numpy() < camera_planes(cam)[1] - 1e-3
            assert near.mean() > 0.5 and np.abs(pa - pb)[near].max() <= 1e-3, (ea.task, cam)


@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rlbench")
    ours, exported, imported = _roundtrip(tmp, FAST_TASKS, cameras=RLBENCH_CAMERAS)
    return tmp, ours, exported, imported


def test_roundtrip_gives_our_keyframes_labels_instructions_and_points(roundtrip):
    tmp, ours, exported, imported = roundtrip
    _assert_same(ours, tmp / "imp", exported, imported)
    ep = read_episode(find_episodes(tmp / "rlb", ["phone_on_base"])[0], RLBENCH_CAMERAS)
    (rec,) = [e for e in imported["episodes"] if e["task"] == "phone_on_base"]
    assert ep.has_ignore_collisions and sorted(ep.actions) == rec["keyframes"]
    # PerAct's own labels (the reached poses) are within the execution error of our commanded ones
    reach = import_rlbench(ImportConfig(src=str(tmp / "rlb"), out=str(tmp / "reached"), labels="reached",
                                        progress=False))
    a, b = load_demos(tmp / "imp").data, load_demos(tmp / "reached").data
    assert reach["episodes"][0]["labels"] == "reached"
    assert 0 < (a["action", "position"] - b["action", "position"]).norm(dim=-1).max() < 0.01
    assert torch.equal(a["action", "gripper_open"], b["action", "gripper_open"])
    assert torch.equal(a["action", "ignore_collisions"], b["action", "ignore_collisions"])


def test_imported_dataset_feeds_the_loss_and_the_actor(roundtrip):
    from nsactor.agents.nsactor import LOSS_KEYS, NSactorConfig
    from nsactor.agents.training import build_agent

    tmp = roundtrip[0]
    data = load_demos(tmp / "imp", batch_size=2, seed=0, se3_augmentation=True)
    assert data.task_names == {0: "slide_block_to_color_target", 1: "phone_on_base"}
    torch.manual_seed(0)
    actor, loss = build_agent(NSactorConfig.cpu(), data.semantic_labels)  # what bc_multitask builds
    out = loss(data.sample())
    assert all(torch.isfinite(out[k]) for k in LOSS_KEYS)
    act = actor(data.sample().exclude("action"))
    assert act["action", "position"].shape == (2, 3) and act["action", "quaternion"].shape == (2, 4)


def test_export_and_import_resume_and_the_recipes_run(roundtrip, tmp_path):
    tmp, ours, exported, imported = roundtrip
    again = import_rlbench(ImportConfig(src=str(tmp / "rlb"), out=str(tmp / "imp"), progress=False))
    assert again["imported"] == 0 and len(again["episodes"]) == len(imported["episodes"])
    with pytest.raises(DatasetError, match="imported with"):
        import_rlbench(ImportConfig(src=str(tmp / "rlb"), out=str(tmp / "imp"), augment_every=10, progress=False))
    proc = subprocess.run([sys.executable, "recipes/import_rlbench.py", f"src={tmp / 'rlb'}", "tasks=[phone_on_base]",
                           f"out={tmp_path / 'imp'}", "workers=1", "progress=false", "augment_every=10"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    meta = read_metadata(tmp_path / "imp")
    assert [e.task for e in meta.episodes] == ["phone_on_base"] and meta.collection["source"] == "rlbench"
    data = load_demos(tmp_path / "imp").data
    assert (~data["is_keyframe"]).any()  # PerAct's demo-augmentation rows
    proc = subprocess.run([sys.executable, "recipes/export_rlbench.py", f"src={ours}", f"out={tmp / 'rlb'}",
                           "progress=false"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "exported 0 episodes" in proc.stdout, proc.stderr[-3000:]


# --------------------------------------------------------------------------------------------
# bad input and layouts
# --------------------------------------------------------------------------------------------
def _copy_task(src_root: Path, dst_root: Path, task="slide_block_to_color_target", as_task=None):
    dst = dst_root / (as_task or task)
    shutil.copytree(src_root / task, dst)
    return dst / "all_variations" / "episodes" / "episode0"


def _tamper(kind: str, ep: Path):
    if kind == "missing png":
        os.unlink(ep / "front_rgb" / "3.png")
        return "3.png: missing PNG"
    if kind == "extra png":
        n = len(list((ep / "front_depth").iterdir()))
        shutil.copy(ep / "front_depth" / "0.png", ep / "front_depth" / f"{n}.png")
        return f"{n}.png: extra file"
    if kind == "truncated pickle":
        data = (ep / LOW_DIM_PICKLE).read_bytes()
        (ep / LOW_DIM_PICKLE).write_bytes(data[: len(data) // 3])
        return "low_dim_obs.pkl: cannot unpickle"
    if kind == "unknown global":
        data = (ep / LOW_DIM_PICKLE).read_bytes().replace(b"rlbench.demo", b"rlbench.demX")
        (ep / LOW_DIM_PICKLE).write_bytes(data)
        return "refused pickle global 'rlbench.demX.Demo'"
    if kind == "depth mode":
        Image.fromarray(np.zeros((64, 64), np.uint8), mode="L").save(ep / "front_depth" / "0.png")
        return "0.png: depth PNG has mode 'L'"
    if kind == "no descriptions":
        os.unlink(ep / VARIATION_DESCRIPTIONS)
        return "variation_descriptions.pkl: missing: the episode has no descriptions"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing png", "extra png", "truncated pickle", "unknown global", "depth mode",
                                  "no descriptions"])
def test_bad_episode_is_named_and_skipped_only_when_asked(roundtrip, tmp_path, kind):
    tmp = roundtrip[0]
    src = tmp_path / "src"
    _copy_task(tmp / "rlb", src, "phone_on_base")  # a good task first, then the bad one
    bad = _copy_task(tmp / "rlb", src, as_task="slide_block_to_color_target")
    expected = _tamper(kind, bad)
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=expected.replace(".", r"\.").replace("(", r"\(")) as err:
        import_rlbench(ImportConfig(src=str(src), out=str(out), progress=False))
    assert "slide_block_to_color_target/all_variations/episodes/episode0" in str(err.value)
    # the good episode before it is committed and readable; nothing of the bad one was written
    meta = read_metadata(out)
    assert [e.task for e in meta.episodes] == ["phone_on_base"]
    assert len(load_demos(out).data) == meta.committed_rows
    res = import_rlbench(ImportConfig(src=str(src), out=str(out), progress=False, skip_bad=True))
    (skipped,) = res["skipped"]
    assert skipped["episode"] == "slide_block_to_color_target/all_variations/episodes/episode0"
    assert expected.split(": ")[-1] in skipped["reason"] and res["imported"] == 0


def test_upstream_and_symlinked_layouts_natural_order_and_junk(roundtrip, tmp_path):
    tmp = roundtrip[0]
    ep = tmp / "rlb" / "slide_block_to_color_target" / "all_variations" / "episodes" / "episode0"
    variation = load_pickle(ep / VARIATION_NUMBER)
    # upstream RLBench: variation<V>/ folders, descriptions there, no variation_number.pkl
    v = tmp_path / "src" / "slide_block_to_color_target" / f"variation{variation}"
    for n in (2, 10):
        shutil.copytree(ep, v / "episodes" / f"episode{n}")
        os.unlink(v / "episodes" / f"episode{n}" / VARIATION_NUMBER)
        shutil.move(v / "episodes" / f"episode{n}" / VARIATION_DESCRIPTIONS, v / VARIATION_DESCRIPTIONS)
    (v / "episodes" / ".DS_Store").write_text("junk")
    # 3D Diffuser Actor's rearranged test set: symlinked episodes
    (tmp_path / "src" / "phone_on_base" / "variation0" / "episodes").mkdir(parents=True)
    os.symlink(tmp / "rlb" / "phone_on_base" / "all_variations" / "episodes" / "episode0",
               tmp_path / "src" / "phone_on_base" / "variation0" / "episodes" / "episode1")
    refs = find_episodes(tmp_path / "src")
    assert [(r.task, r.number, r.variation_folder) for r in refs] == [
        ("phone_on_base", 1, 0), ("slide_block_to_color_target", 2, variation),
        ("slide_block_to_color_target", 10, variation)]
    res = import_rlbench(ImportConfig(src=str(tmp_path / "src"), out=str(tmp_path / "out"), progress=False))
    assert [e["variation"] for e in res["episodes"]] == [0, variation, variation] and not res["skipped"]
    assert res["episodes"][1]["instruction"] == res["episodes"][2]["instruction"]


def test_unregistered_tasks_get_their_own_ids(roundtrip, tmp_path):
    tmp = roundtrip[0]
    _copy_task(tmp / "rlb", tmp_path / "src", as_task="close_jar")
    _copy_task(tmp / "rlb", tmp_path / "src", "phone_on_base")
    res = import_rlbench(ImportConfig(src=str(tmp_path / "src"), out=str(tmp_path / "out"), progress=False))
    assert res["task_ids"] == {"close_jar": 1000, "phone_on_base": registered_tasks().index("phone_on_base")}
    data = load_demos(tmp_path / "out", tasks=["close_jar"])
    assert set(data.data["task_id"].reshape(-1).tolist()) == {1000}
    assert data.task_names[1000] == "close_jar"


@pytest.mark.slow
def test_roundtrip_every_registered_task_with_two_workers(tmp_path):
    ours, exported, imported = _roundtrip(tmp_path, registered_tasks(), workers=2)
    assert len(imported["episodes"]) == len(registered_tasks())
    _assert_same(ours, tmp_path / "imp", exported, imported)


def test_bc_multitask_trains_on_an_imported_dataset_and_skips_the_closed_loop_of_unknown_tasks(roundtrip, tmp_path):
    tmp = roundtrip[0]
    src = tmp_path / "src"
    ep = _copy_task(tmp / "rlb", src, as_task="close_jar")  # a task outside our suite
    shutil.copytree(ep, ep.parent / "episode1")  # a held-out episode
    import_rlbench(ImportConfig(src=str(src), out=str(tmp_path / "imp"), progress=False))
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "recipes/bc_multitask.py", f"data.dir={tmp_path / 'imp'}", f"out={out}", "demos_per_task=1",
         "data.image_size=64", "tokenizer.pretrain_steps=2", "tokenizer.batch_size=4", "progress=false",
         "train.batch_size=2", "train.warmup_steps=1", "train.steps=2", "train.log_every=1", "train.eval_every=0",
         "eval.episodes_per_task=1", "eval.heldout_demos=1"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "closed-loop evaluation skipped for ['close_jar']" in proc.stdout
    run = __import__("json").loads((out / "run.json").read_text())
    assert run["final"] == {} and run["heldout_accuracy"]["rows"] == 2  # the held-out episode's two keyframes
    assert set(run["heldout_accuracy"]["tasks"]) == {"close_jar"}
    assert "Held-out imported episodes" in (out / "results.md").read_text()


_FAKE_RLBENCH = {
    # RLBench's classes take constructor arguments; pickle never calls __init__, so a loader with the real classes
    # reads our files as these do
    "rlbench/__init__.py": "",
    "rlbench/demo.py": "class Demo:\n    def __init__(self, observations, random_seed=None, num_reset_attempts=None):\n"
                       "        raise AssertionError('pickle must not call __init__')\n"
                       "    def __len__(self):\n        return len(self._observations)\n"
                       "    def __getitem__(self, i):\n        return self._observations[i]\n",
    "rlbench/backend/__init__.py": "",
    "rlbench/backend/observation.py": "class Observation:\n    def __init__(self, *args):\n"
                                      "        raise AssertionError('pickle must not call __init__')\n",
}
_LOADER = """
import os, pickle, sys
import numpy as np
from rlbench.demo import Demo
from rlbench.backend.observation import Observation
ep = sys.argv[1]
with open(os.path.join(ep, 'low_dim_obs.pkl'), 'rb') as f:
    demo = pickle.load(f)  # RLBench's loader: a plain pickle.load with its own classes
assert type(demo) is Demo and all(type(o) is Observation for o in demo._observations)
n = len(demo)
# its 'Broken dataset assumption' check: every rgb and depth folder of the five cameras holds len(demo) files
for cam in ('left_shoulder', 'right_shoulder', 'overhead', 'wrist', 'front'):
    for kind in ('rgb', 'depth'):
        assert len(os.listdir(os.path.join(ep, cam + '_' + kind))) == n, (cam, kind)
o = demo[n - 1]
assert o.gripper_pose.shape == (7,) and o.gripper_pose.dtype == np.float64 and isinstance(o.gripper_open, float)
assert o.misc['front_camera_intrinsics'][0, 0] < 0 and o.ignore_collisions.shape == ()
with open(os.path.join(ep, 'variation_descriptions.pkl'), 'rb') as f:
    assert isinstance(pickle.load(f)[0], str)
print('ok', n)
"""


def test_rlbench_s_own_loader_reads_our_export(roundtrip, tmp_path):
    tmp, _, exported, _ = roundtrip  # exported with all five cameras
    for rel, text in _FAKE_RLBENCH.items():
        (tmp_path / "fake" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "fake" / rel).write_text(text)
    rec = exported["episodes"][0]
    ep = tmp / "rlb" / rec["task"] / "all_variations" / "episodes" / rec["episode"]
    proc = subprocess.run([sys.executable, "-c", _LOADER, str(ep)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(tmp_path / "fake")})
    assert proc.returncode == 0 and proc.stdout.split() == ["ok", str(rec["frames"])], proc.stderr
