"""Demo datasets: crash-safe resume, integrity errors, task-uniform sampling, SE(3) augmentation, vocabularies."""

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
from kill_when import kill_when
from nsactor.envs import keys as K
from nsactor.envs import make_env
from nsactor.envs.data import CollectionConfig, DatasetError, collect_demos, load_demos, read_metadata
from nsactor.envs.data.storage import DatasetSpec, DemoWriter
from nsactor.envs.geometry import point_to_voxel_index, quat_to_discrete_euler
from nsactor.envs.keys import EPISODE_ID, INSTRUCTION_ID, IS_KEYFRAME, ROT_BINS
from nsactor.envs.sim.task import Keyframe
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[3]
TASKS = ["phone_on_base", "slide_block_to_color_target"]
SMALL = dict(cameras=("front",), image_size=32, nerf_views=2, nerf_image_size=16)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    stats = collect_demos(CollectionConfig(tasks=TASKS, demos_per_task=2, out=str(out), workers=1, seed=0,
                                           augment_every=10, progress=False, **SMALL))
    assert stats["demos"] == 4
    return out


def test_collect_stats_schema(dataset):
    stats = json.loads((dataset / "collect_stats.json").read_text())
    assert {"demos", "workers", "demos_per_minute", "bytes_per_transition"} <= set(stats)
    assert isinstance(stats["demos"], int) and isinstance(stats["bytes_per_transition"], int)
    assert stats["bytes_per_transition"] == DatasetSpec(**{**SMALL, "nerf_semantics": True}).bytes_per_row()


def test_instructions_round_trip_for_every_row(dataset):
    ds = load_demos(dataset, task_uniform=False)
    meta = ds.meta
    env = {t: make_env(t, cameras=(), nerf_views=0) for t in TASKS}
    for ep in meta.episodes:
        rows = ds.data[ep.start: ep.start + ep.rows]
        assert bool((rows[EPISODE_ID] == ep.episode_id).all())
        for iid in rows[INSTRUCTION_ID].reshape(-1).tolist():
            assert ds.instruction(iid) == ep.instruction
        env[ep.task].reset_scene(ep.seed)
        assert env[ep.task].instruction == ep.instruction  # the string the env gave for that scene
    assert len(set(ds.instructions)) == len(ds.instructions)
    assert len(ds) == meta.committed_rows
    # a selection's length is its own rows' (the recipes print it as the rows trained on)
    first = load_demos(dataset, task_uniform=False, episodes=range(1), tasks=TASKS[:1])
    assert len(first) == len(first.data) == sum(e.rows for e in meta.episodes if e.index == 0 and e.task == TASKS[0])
    # a sampled batch maps back to real strings
    batch = load_demos(dataset, batch_size=16, seed=0).sample()
    assert all(isinstance(ds.instruction(i), str) for i in batch[INSTRUCTION_ID].reshape(-1).tolist())


def test_demo_augmentation_rows_pair_frames_with_the_next_keyframe(dataset):
    ds = load_demos(dataset, task_uniform=False)
    keyframe = ds.data[IS_KEYFRAME].reshape(-1)
    assert bool(keyframe.any()) and bool((~keyframe).any())
    for ep in ds.meta.episodes:
        rows = ds.data[ep.start: ep.start + ep.rows]
        kf = rows[IS_KEYFRAME].reshape(-1)
        assert int(kf.sum()) == ep.keyframes
        # an augmentation row carries the action of the keyframe row it follows
        for i in torch.nonzero(~kf).reshape(-1).tolist():
            j = max(k for k in range(i) if kf[k])
            torch.testing.assert_close(rows[i][K.ACTION, K.POSITION], rows[j][K.ACTION, K.POSITION])


def test_two_workers_write_the_bytes_one_worker_writes(dataset, tmp_path):
    """Demos are committed in job order, not in the order workers finish them: the storage is the same file for
    file whatever the number of workers."""
    out = tmp_path / "w2"
    collect_demos(CollectionConfig(tasks=TASKS, demos_per_task=2, out=str(out), workers=2, seed=0, augment_every=10,
                                   progress=False, **SMALL))
    files = sorted(p.relative_to(dataset) for p in (dataset / "storage").rglob("*.memmap"))
    assert len(files) > 10
    for f in files:
        assert (dataset / f).read_bytes() == (out / f).read_bytes(), f
    for f in ("instructions.json", "semantics.json"):
        assert (dataset / f).read_text() == (out / f).read_text()
    assert read_metadata(dataset).episodes == read_metadata(out).episodes


def _replay(task, seed, actions):
    env = make_env(task, cameras=(), nerf_views=0)
    env.reset_scene(seed)
    for a in actions:
        env.executor.execute(Keyframe(a[K.POSITION].numpy(), a[K.QUATERNION].numpy(), int(a[K.GRIPPER_OPEN]),
                                      int(a[K.IGNORE_COLLISIONS])))
    ok = env.task.success(env.sim)
    env.close()
    return ok


def test_killed_collection_resumes_to_exactly_the_requested_demos(tmp_path):
    out = tmp_path / "demos"
    cmd = [sys.executable, "recipes/collect_demos.py", f"tasks=[{','.join(TASKS)}]", "demos_per_task=2",
           "workers=1", "seed=5", f"out={out}", "progress=false", "image_size=32", "nerf_views=2",
           "nerf_image_size=16"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # kill as soon as one demo is committed, before the run can finish
    workers = kill_when(proc, lambda: (out / "metadata.json").exists() and read_metadata(out).committed_rows > 0,
                        "collection", poll=0.05)
    # the env workers die with the killed collector instead of lingering as orphans
    _, alive = psutil.wait_procs(workers, timeout=15)
    assert not alive, [p.cmdline()[-1][:80] for p in alive]
    first = read_metadata(out)
    assert 0 < len(first.episodes) < 4
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    meta = read_metadata(out)
    assert meta.to_json()["demos_per_task"] == {t: 2 for t in TASKS}
    assert len({e.episode_id for e in meta.episodes}) == len(meta.episodes) == 4
    assert len({(e.task, e.index) for e in meta.episodes}) == 4
    assert [(e.task, e.index) for e in meta.episodes[: len(first.episodes)]] == \
        [(e.task, e.index) for e in first.episodes]  # nothing committed before the kill was lost
    ds = load_demos(out, task_uniform=False)
    for ep in meta.episodes:
        rows = ds.data[ep.start: ep.start + ep.rows]
        actions = [rows[i][K.ACTION] for i in range(ep.rows) if bool(rows[i][IS_KEYFRAME])]
        assert _replay(ep.task, ep.seed, actions), f"stored demo {ep} does not replay to success"


def test_a_second_collector_of_the_same_folder_waits_for_the_first(tmp_path):
    """Two recipes started together on one folder both found it empty and both wrote into it (a reader then saw a
    truncated file). A collector now holds ``<folder>.lock`` while it writes: one that finds it held waits, then
    collects only what is still missing."""
    import threading

    from filelock import FileLock

    out = tmp_path / "demos"
    cfg = CollectionConfig(tasks=["phone_on_base"], demos_per_task=1, out=str(out), workers=1, seed=0,
                           progress=False, **SMALL)
    held = FileLock(f"{out.resolve()}.lock")
    held.acquire()
    stats = {}
    thread = threading.Thread(target=lambda: stats.update(collect_demos(cfg)))
    thread.start()
    thread.join(timeout=3.0)
    assert thread.is_alive() and not out.exists()  # waiting, nothing written
    held.release()
    thread.join(timeout=300)
    assert not thread.is_alive() and stats["demos"] == 1
    assert collect_demos(cfg)["demos"] == 0  # the next one finds the demo committed
    assert read_metadata(out).to_json()["demos_per_task"] == {"phone_on_base": 1}


def test_a_dataset_of_another_scene_version_is_not_completed(tmp_path):
    """Demos rendered under other cameras or another table are refused, not mixed with new ones."""
    import json

    from nsactor.envs.sim.arena import SCENE_VERSION

    out = tmp_path / "demos"
    cfg = CollectionConfig(tasks=["phone_on_base"], demos_per_task=1, out=str(out), workers=1, seed=0,
                           progress=False, **SMALL)
    collect_demos(cfg)
    assert read_metadata(out).collection["scene_version"] == SCENE_VERSION
    meta = json.loads((out / "metadata.json").read_text())
    meta["collection"]["scene_version"] = SCENE_VERSION - 1
    (out / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=f"scene version {SCENE_VERSION - 1}"):
        collect_demos(replace(cfg, demos_per_task=2))


def _copy(src, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def test_truncated_file_is_named(dataset, tmp_path):
    d = _copy(dataset, tmp_path)
    f = d / "storage" / "cameras" / "front" / "rgb.memmap"
    with open(f, "r+b") as fh:
        fh.truncate(f.stat().st_size // 2)
    with pytest.raises(DatasetError, match=r"rgb\.memmap: truncated"):
        load_demos(d)


def test_tampered_file_fails_checksum(dataset, tmp_path):
    d = _copy(dataset, tmp_path)
    f = d / "storage" / "action" / "position.memmap"
    with open(f, "r+b") as fh:
        fh.seek(4)
        fh.write(b"\x7f\x7f\x7f\x7f")
    with pytest.raises(DatasetError, match=r"position\.memmap: checksum mismatch"):
        load_demos(d)


def test_wrong_schema_version_is_named(dataset, tmp_path):
    d = _copy(dataset, tmp_path)
    meta = json.loads((d / "metadata.json").read_text())
    meta["schema_version"] = 999
    (d / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"metadata\.json: schema version 999"):
        load_demos(d)


def test_missing_metadata_is_named(dataset, tmp_path):
    d = _copy(dataset, tmp_path)
    os.remove(d / "metadata.json")
    with pytest.raises(DatasetError, match=r"metadata\.json: missing dataset metadata"):
        load_demos(d)


def _synthetic(tmp_path, counts):
    """A dataset written with DemoWriter from synthetic rows (no simulation): task t gets counts[t] rows."""
    spec = DatasetSpec(cameras=("front",), image_size=8, nerf_views=0)
    w = DemoWriter(tmp_path / "syn", spec, capacity=sum(counts))
    for tid, n in enumerate(counts):
        rows = spec.row_template().expand(n).clone()
        rows[K.TASK_ID] = torch.full((n, 1), tid)
        rows[IS_KEYFRAME] = torch.ones(n, 1, dtype=torch.bool)
        w.add_demo(rows, f"task{tid}", 0, 0, 0, f"instruction {tid}", [])
    return tmp_path / "syn"


def test_writer_stores_every_byte_and_maps_semantic_ids(tmp_path):
    """Random rows through the writer's three paths (the first demo creates the memmap, later ones are written with
    pwrite, one grows the storage) read back bitwise, with task-local semantic ids mapped to the vocabulary's."""
    spec = DatasetSpec(cameras=("front",), image_size=8, nerf_views=2, nerf_image_size=4)
    g = torch.Generator().manual_seed(0)
    w = DemoWriter(tmp_path / "w", spec, capacity=4)
    demos = []
    for d, (n, labels) in enumerate([(2, ["table", "cup"]), (3, ["cup", "plate", "table"]), (4, ["plate"])]):
        rows = spec.row_template().expand(n).clone()
        for key, leaf in rows.items(True, True):
            if leaf.dtype.is_floating_point:
                rows.set(key, torch.randn(leaf.shape, generator=g).to(leaf.dtype))
            elif leaf.dtype != torch.bool:
                rows.set(key, torch.randint(0, 100, leaf.shape, generator=g).to(leaf.dtype))
        rows[(K.NERF, K.SEMANTIC)] = torch.randint(-1, len(labels), rows[(K.NERF, K.SEMANTIC)].shape, generator=g,
                                                   dtype=torch.int16)
        demos.append((rows.clone(), labels))
        w.add_demo(rows, "t", d, d, 0, f"instruction {d}", labels)
    assert read_metadata(tmp_path / "w").capacity >= 9  # grew past 4 rows
    ds = load_demos(tmp_path / "w", task_uniform=False)  # checksums verified
    for ep, (rows, labels) in zip(ds.meta.episodes, demos, strict=True):
        got = ds.data[ep.start: ep.start + ep.rows]
        for key in rows.keys(True, True):
            if key in ((K.NERF, K.SEMANTIC), INSTRUCTION_ID, EPISODE_ID):
                continue
            assert torch.equal(got.get(key), rows.get(key)), key
        local = rows[(K.NERF, K.SEMANTIC)].long()
        want = torch.tensor([ds.semantic_labels.index(s) for s in labels] + [-1])[local]  # -1 indexes the last
        assert torch.equal(got[(K.NERF, K.SEMANTIC)].long(), want)
    bad = demos[0][0].clone()
    bad[(K.NERF, K.SEMANTIC)][0, 0, 0, 0] = 2
    with pytest.raises(ValueError, match=r"span \[-1, 2\], expected \[-1, 1\]"):
        w.add_demo(bad, "t", 9, 9, 0, "instruction 0", ["table", "cup"])


def test_task_uniform_sampling_within_5_percent(tmp_path):
    root = _synthetic(tmp_path, [40, 200, 1000])  # very unbalanced
    ds = load_demos(root, batch_size=100, task_uniform=True, seed=0)
    ids = torch.cat([ds.sample()[K.TASK_ID].reshape(-1) for _ in range(100)])  # 10k samples
    freq = torch.bincount(ids, minlength=3).float() / len(ids)
    assert torch.all((freq - 1 / 3).abs() <= 0.05 / 3), freq
    plain = load_demos(root, batch_size=100, task_uniform=False, seed=0)
    ids = torch.cat([plain.sample()[K.TASK_ID].reshape(-1) for _ in range(100)])
    assert torch.bincount(ids, minlength=3)[2] > 0.6 * len(ids)  # without it, the big task dominates


def test_se3_augmentation_keeps_labels_consistent_with_the_scene(dataset):
    """The augmented action lands where the same perturbation moves the next keyframe's gripper."""
    ds = load_demos(dataset, task_uniform=False, se3_augmentation=True, keyframes_only=True, seed=1)
    data = ds.data
    nxt = {}  # row -> the next keyframe row of the same episode (whose ee_pose is where the action went)
    for ep in ds.meta.episodes:
        idx = [i for i in range(len(data)) if int(data[i][EPISODE_ID]) == ep.episode_id]
        for a, b in zip(idx[:-1], idx[1:], strict=True):
            nxt[a] = b
    rows = torch.tensor(sorted(nxt))
    batch = ds.buffer._transform(data[rows].clone())  # the buffer's sample-time transform
    T = batch["se3_perturbation"]
    assert not torch.allclose(T, torch.eye(4).expand_as(T))
    ee_next = data[torch.tensor([nxt[int(r)] for r in rows])][K.EE_POSE]
    moved = (T[:, :3, :3] @ ee_next[:, :3, None]).squeeze(-1) + T[:, :3, 3]
    for D in (100, 48):
        np.testing.assert_array_equal(point_to_voxel_index(batch[K.ACTION, K.POSITION], grid_size=D),
                                      point_to_voxel_index(batch[K.ACTION, K.POSITION].numpy(), grid_size=D))
    # the executed TCP (the next keyframe's pose, moved by the same perturbation) is within a few mm of the goal
    dist_m = (moved - batch[K.ACTION, K.POSITION]).norm(dim=-1)
    assert float(dist_m.max()) < 0.005, dist_m
    yaw = torch.atan2(T[:, 1, 0], T[:, 0, 0])
    q_yaw = torch.stack([torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)], -1)
    from nsactor.envs.geometry import quat_angle_deg, quat_multiply
    q_next_moved = quat_multiply(q_yaw.numpy(), ee_next[:, 3:].numpy())
    assert np.all(quat_angle_deg(q_next_moved, batch[K.ACTION, K.QUATERNION].numpy()) < 1.0)
    np.testing.assert_array_equal(batch[K.ACTION, ROT_BINS].numpy(),
                                  quat_to_discrete_euler(batch[K.ACTION, K.QUATERNION].numpy()))
    # every perturbed action stays in bounds
    from nsactor.envs.geometry import SCENE_BOUNDS, in_bounds
    assert bool(np.all(in_bounds(batch[K.ACTION, K.POSITION].numpy(), SCENE_BOUNDS)))
    # cameras moved rigidly with the scene
    ext0 = data[rows][K.CAMERAS, "front", K.EXTRINSICS]
    torch.testing.assert_close(batch[K.CAMERAS, "front", K.EXTRINSICS], T @ ext0)


def test_se3_canonical_yaw_flips_turned_labels_back_to_the_experts_convention(dataset):
    """canonical_yaw: a label turned past +-90 degrees of yaw is flipped pi about the tool axis (the same parallel-jaw
    grasp), so it is the canonical one the expert gives that scene; without it, some turned labels are not."""
    from nsactor.envs.data import SE3AugmentationConfig
    from nsactor.envs.data.sampling import canonical_yaw_tasks
    from nsactor.envs.geometry import quat_angle_deg, quat_multiply, tool_x_world_x

    plain = load_demos(dataset, task_uniform=False, se3_augmentation=True, keyframes_only=True, seed=1)
    canon = load_demos(dataset, task_uniform=False, keyframes_only=True, seed=1,
                       se3_augmentation=SE3AugmentationConfig(canonical_yaw=True))
    data = plain.data
    # both experts (phone, slide) label canonical grasps, so both tasks are in the set
    assert sorted(canon.augmentation.canonical_task_ids.tolist()) == sorted(set(data[K.TASK_ID].reshape(-1).tolist()))
    assert np.all(tool_x_world_x(data[K.ACTION, K.QUATERNION]) >= -1e-4)
    p = data[K.ACTION, K.POSITION].double().numpy()
    for yaw_deg in (60.0, -60.0, 120.0):
        c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
        T = np.tile(np.eye(4), (len(p), 1, 1))
        T[:, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:, :3, 3] = p - p @ T[0, :3, :3].T  # about each action position, as the augmentation turns
        turned = plain.augmentation.apply(data.clone(), T)[K.ACTION, K.QUATERNION]
        fixed = canon.augmentation.apply(data.clone(), T)[K.ACTION, K.QUATERNION]
        flipped = tool_x_world_x(turned) < 0
        assert flipped.any()  # the plain augmentation leaves uncanonical labels (what this option mends)
        assert np.all(tool_x_world_x(fixed) >= -1e-4)
        angle = quat_angle_deg(turned.numpy(), fixed.numpy())
        assert np.all(angle[~flipped] < 1e-3)
        assert np.all(np.abs(angle[flipped] - 180.0) < 1e-2)
        # the flip is pi about the tool z axis: the tool z (approach) axis is the same
        pi_z = np.array([0.0, 0.0, 0.0, 1.0])
        back = quat_multiply(fixed[flipped].numpy(), np.tile(pi_z, (int(flipped.sum()), 1)))
        assert np.all(quat_angle_deg(back, turned[flipped].numpy()) < 1e-2)
    # a task with a row on the other side of the convention (e.g. the drawer's yaw-split grasp) is left out
    rows = TensorDict({K.TASK_ID: torch.tensor([[0], [0], [1], [1]]),
                       K.ACTION: TensorDict({K.QUATERNION: torch.tensor(
                           [[0.0, 1.0, 0.0, 0.0], [0.0, 0.9, 0.44, 0.0], [0.0, 1.0, 0.0, 0.0],
                            [0.0, 0.0, 1.0, 0.0]])}, batch_size=[4])}, batch_size=[4])
    assert canonical_yaw_tasks(rows).tolist() == [0]


def test_se3_canonical_yaw_open_flips_the_open_hand_rows_of_a_task_whose_held_rows_turn():
    """canonical_yaw='open': a task whose held-object rows leave the half circle (drag, tap) is out of the whole-task
    set, but its rows observed with the hand open (before the grasp) are flipped back to the canonical grasp; a
    held row is turned with the scene and never flipped (the turn that follows depends on the grasp taken)."""
    from nsactor.envs.data import SE3AugmentationConfig
    from nsactor.envs.data.sampling import SE3Augmentation, canonical_yaw_tasks
    from nsactor.envs.geometry import quat_angle_deg, tool_x_world_x

    down = [0.0, 1.0, 0.0, 0.0]  # top-down, tool x along world +x: canonical
    turned = [0.0, 0.0, 1.0, 0.0]  # top-down, tool x along world -x: the other grasp of the pair
    B = 4
    rows = TensorDict({
        K.TASK_ID: torch.tensor([[0], [0], [1], [1]]),
        K.PROPRIO: torch.tensor([[1.0, 0.04, 0.04, -1.0], [0.0, 0.0, 0.0, 0.0], [1.0, 0.04, 0.04, -1.0],
                                 [1.0, 0.04, 0.04, 0.0]]),
        K.ACTION: TensorDict({K.POSITION: torch.full((B, 3), 0.2), K.QUATERNION: torch.tensor([down, turned, down,
                                                                                                turned])},
                             batch_size=[B]),
        K.EE_POSE: torch.tensor([[0.2, 0.0, 1.0, *down]] * B),
        K.CAMERAS: TensorDict({}, batch_size=[B]),
    }, batch_size=[B])
    # task 0: its open-hand label is canonical, its held one is not; task 1 has an open-hand row on the other side
    assert canonical_yaw_tasks(rows).tolist() == []
    assert canonical_yaw_tasks(rows, open_only=True).tolist() == [0]
    ds_open = SE3Augmentation(SE3AugmentationConfig(canonical_yaw="open"), canonical_task_ids=torch.tensor([]),
                              canonical_open_task_ids=torch.tensor([0]))
    plain = SE3Augmentation(SE3AugmentationConfig())
    c, s = np.cos(np.radians(120.0)), np.sin(np.radians(120.0))
    T = np.tile(np.eye(4), (B, 1, 1))
    T[:, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    q_plain = plain.apply(rows.clone(), T)[K.ACTION, K.QUATERNION]
    q_open = ds_open.apply(rows.clone(), T)[K.ACTION, K.QUATERNION]
    angle = quat_angle_deg(q_plain.numpy(), q_open.numpy())
    assert tool_x_world_x(q_plain[:1]) < 0 and tool_x_world_x(q_open[:1]) >= -1e-4  # the open row: flipped back
    assert abs(angle[0] - 180.0) < 1e-2
    assert np.all(angle[1:] < 1e-3)  # the held row of task 0 and both rows of task 1: turned with the scene only
    with pytest.raises(ValueError, match="canonical_yaw.*'held'"):
        SE3AugmentationConfig(canonical_yaw="held")


def test_training_dataset_takes_the_canonical_yaw_scope_from_the_train_config(dataset):
    """train.se3_canonical_yaw reaches the augmentation as YAML gives it: false, true (whole tasks) or 'open'."""
    from nsactor.agents.training import dataset_for_training
    from omegaconf import OmegaConf

    base = {"batch_size": 4, "task_uniform": True, "se3_augmentation": True, "use_augmentation_frames": False}
    aug = {v: dataset_for_training(dataset, OmegaConf.create({**base, "se3_canonical_yaw": v}), seed=0).augmentation
           for v in (False, True, "open")}
    assert aug[False].canonical_task_ids is None and aug[False].canonical_open_task_ids is None
    assert aug[True].canonical_task_ids is not None and aug[True].canonical_open_task_ids is None
    assert aug["open"].config.canonical_yaw == "open" and aug["open"].canonical_open_task_ids is not None


def test_se3_yaw_range_is_the_configured_one_and_bad_ranges_are_refused():
    """yaw_deg bounds the augmentation's yaw (180: the whole circle, as probed for the full-circle tasks); a range
    outside [0, 180] degrees or a non-positive step is refused with the value named."""
    from nsactor.envs.data import SE3AugmentationConfig
    from nsactor.envs.data.sampling import SE3Augmentation

    positions = np.tile([[0.2, 0.0, 0.9]], (400, 1))  # the bounds' middle: every perturbation is admissible
    for yaw_deg in (45.0, 180.0):
        aug = SE3Augmentation(SE3AugmentationConfig(yaw_deg=yaw_deg), generator=torch.Generator().manual_seed(0))
        T = aug.perturbations(positions)
        yaws = np.degrees(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
        assert np.abs(yaws).max() <= yaw_deg + 1e-6
        assert np.abs(yaws).max() >= yaw_deg - 5.0  # the range is used, not only its middle
        np.testing.assert_allclose(np.round(yaws / 5.0) * 5.0, yaws, atol=1e-6)  # 5-degree steps (PerAct)
    for bad in (-5.0, 190.0):
        with pytest.raises(ValueError, match=rf"\(train.se3_yaw_deg\) must be in \[0, 180\] degrees, got {bad}"):
            SE3AugmentationConfig(yaw_deg=bad)
    with pytest.raises(ValueError, match="yaw_step_deg must be > 0"):
        SE3AugmentationConfig(yaw_step_deg=0.0)


def test_writer_rejects_a_different_spec(dataset):
    with pytest.raises(DatasetError, match="use another folder"):
        DemoWriter(dataset, DatasetSpec(cameras=("front",), image_size=64, nerf_views=2, nerf_image_size=16), 10)


def test_sample_is_a_tensordict(dataset):
    b = load_demos(dataset, batch_size=4, seed=0).sample()
    assert isinstance(b, TensorDict) or hasattr(b, "batch_size")
    assert b[K.CAMERAS, "front", K.DEPTH].dtype == torch.float16


@pytest.mark.parametrize("task_uniform", [True, False])
def test_rank_shards_concatenate_to_the_one_process_batch(dataset, task_uniform):
    """Data-parallel sampling: the shards of all ranks are exactly the one-process batch (indices, SE(3))."""
    def opened():
        return load_demos(dataset, batch_size=6, task_uniform=task_uniform, se3_augmentation=True, seed=11,
                          keyframes_only=True, verify=False)

    one, ranks = opened(), [opened() for _ in range(3)]
    for _ in range(3):
        full = one.sample()
        shards = torch.cat([ranks[r].sample_shard(r, 3) for r in range(3)])
        assert list(full["instruction"]) == list(shards["instruction"])
        for key in full.exclude("instruction").keys(True, True):
            assert torch.equal(full[key], shards[key]), key
    with pytest.raises(ValueError, match="split evenly"):
        ranks[0].sample_shard(0, 4)
