"""engine=ray: collection and evaluation on a two-node Ray cluster on 127.0.0.1 give what engine=local gives,
and survive a killed worker."""

import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import fixed_policy
import psutil
import pytest
import torch
from fixed_policy import FixedPose
from nsactor.envs import keys as K
from nsactor.envs.data import (
    CollectionConfig,
    EvalConfig,
    collect_demos,
    collect_labelled_rollouts,
    evaluate_policy,
    load_demos,
    read_metadata,
)
from nsactor.envs.experts import ExpertPolicy, oracle_mix_factory
from nsactor.envs.keys import EPISODE_ID, INSTRUCTION_ID
from nsactor.envs.seeding import episode_seeds

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[3]
TASKS = ["phone_on_base", "slide_block_to_color_target"]
SMALL = dict(cameras=("front",), image_size=32, nerf_views=2, nerf_image_size=16)
RAY_BIN = str(Path(sys.executable).with_name("ray"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """A Ray head and a second node joined by its address, one CPU each, both on this machine."""
    port = _free_port()
    common = ["--num-cpus=1", "--object-store-memory=200000000", "--disable-usage-stats"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    # Recent Ray starts clusters with token authentication on: every node and this driver read the token from
    # ~/.ray/auth_token (what `ray.init()` writes for a local instance); make one if this machine has none yet.
    # Older Ray has no such command and no token: the failed call is harmless.
    subprocess.run([RAY_BIN, "get-auth-token", "--generate"], capture_output=True, env=env, timeout=120)
    subprocess.run([RAY_BIN, "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1",
                    "--include-dashboard=false", *common], check=True, capture_output=True, env=env, timeout=120)
    address = f"127.0.0.1:{port}"
    try:
        subprocess.run([RAY_BIN, "start", f"--address={address}", "--node-ip-address=127.0.0.1", *common],
                       check=True, capture_output=True, env=env, timeout=120)
        ray.init(address=address)
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        # the tests' own policy classes travel to the workers by value (these files are not an installed module)
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        ray.cloudpickle.register_pickle_by_value(fixed_policy)
        yield address
    finally:
        ray.shutdown()
        subprocess.run([RAY_BIN, "stop", "--force"], capture_output=True, timeout=120)


def _demos(root):
    """Every stored demo as {(task, index): (seed, instruction, rows with vocabulary ids decoded)}."""
    ds = load_demos(root, task_uniform=False)
    out = {}
    for ep in ds.meta.episodes:
        rows = ds.data[ep.start: ep.start + ep.rows].clone()
        instruction = ds.instructions[int(rows[0][INSTRUCTION_ID])]
        semantic = rows.get((K.NERF, "semantic"))  # dataset-level label ids: order depends on commit order
        names = [ds.semantic_labels[i] for i in semantic.reshape(-1).tolist()]
        out[(ep.task, ep.index)] = (ep.seed, instruction, names,
                                    rows.exclude(EPISODE_ID, INSTRUCTION_ID, (K.NERF, "semantic")))
    return out


def _assert_same_demos(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        (sa, ia, na, ra), (sb, ib, nb, rb) = a[k], b[k]
        assert (sa, ia) == (sb, ib), k
        assert na == nb, k
        assert ra.batch_size == rb.batch_size, k
        for key in ra.keys(True, True):
            assert torch.equal(ra[key], rb[key]), (k, key)


@pytest.fixture(scope="module")
def local_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    collect_demos(CollectionConfig(tasks=TASKS, demos_per_task=3, out=str(out), workers=2, seed=5, progress=False,
                                   **SMALL))
    return out


def test_ray_collection_gives_the_local_rows(cluster, local_demos, tmp_path):
    stats = collect_demos(CollectionConfig(tasks=TASKS, demos_per_task=3, out=str(tmp_path / "ray"), workers=2,
                                           seed=5, progress=False, engine="ray", ray_address=cluster, **SMALL))
    assert stats["engine"] == "ray" and stats["demos"] == 6 and stats["worker_restarts"] == 0
    _assert_same_demos(_demos(local_demos), _demos(tmp_path / "ray"))


def _ray_workers(name: str, address: str) -> list[psutil.Process]:
    """This cluster's Ray workers running ``name``. A worker is a child of its node's raylet, whose
    ``--gcs-address`` ends with the cluster's port (its host part is the machine's address, not always the one we
    passed): another cluster on the machine (e.g. a second test run) is left alone."""
    gcs_port = ":" + address.rsplit(":", 1)[1]
    procs = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        if cmd and cmd[0].startswith(f"ray::{name}"):
            try:
                if any(arg.startswith("--gcs-address=") and arg.endswith(gcs_port)
                       for parent in p.parents() for arg in parent.cmdline()):
                    procs.append(p)
            except psutil.Error:  # the process or a parent ended meanwhile
                pass
    return procs


def test_killed_ray_worker_loses_nothing_and_its_demo_is_redone(cluster, local_demos, tmp_path):
    out = tmp_path / "ray"
    cmd = [sys.executable, "recipes/collect_demos.py", f"tasks=[{','.join(TASKS)}]", "demos_per_task=3",
           "workers=2", "seed=5", f"out={out}", "progress=false", "engine=ray", f"ray.address={cluster}",
           "image_size=32", "nerf_views=2", "nerf_image_size=16"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.time() + 240
    try:
        while time.time() < deadline and killed is None:  # kill a busy worker once a first demo is committed
            if (out / "metadata.json").exists() and read_metadata(out).committed_rows > 0:
                busy = _ray_workers("RolloutActor.run", cluster)
                if busy:
                    killed = busy[0].pid
                    os.kill(killed, signal.SIGKILL)
                    committed = [(e.task, e.index) for e in read_metadata(out).episodes]
            if proc.poll() is not None:
                break
            time.sleep(0.02)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, f"no busy Ray worker to kill before the run ended: {stderr[-2000:]}"
    assert proc.returncode == 0, stderr[-3000:]
    assert "worker_restarts=1" in stdout or "worker_restarts=2" in stdout, stdout
    meta = read_metadata(out)
    assert [(e.task, e.index) for e in meta.episodes][: len(committed)] == committed  # nothing committed was lost
    _assert_same_demos(_demos(local_demos), _demos(out))  # and the killed worker's demo was redone


class CrashingExpert(ExpertPolicy):
    """The expert, except that it kills its own process on one scene."""

    def __init__(self, bad_seed: int):
        super().__init__()
        self.bad_seed = bad_seed

    def forward(self, td):
        if int(td[K.EPISODE_SEED]) == self.bad_seed:
            os._exit(3)
        return super().forward(td)


def _eval_cfg(engine, address=None, **kw):
    return EvalConfig(tasks=TASKS, episodes_per_task=4, workers=2, seed=4, env_kwargs=dict(cameras=(), nerf_views=0),
                      progress=False, engine=engine, ray_address=address, **kw)


def _outcomes(res):
    return [(r["task"], r["index"], r["seed"], r["success"], r["keyframes"], r["error"]) for r in res["episodes"]]


def test_ray_evaluation_gives_the_local_outcomes(cluster):
    factory = functools.partial(oracle_mix_factory, FixedPose, (K.POSITION, K.GRIPPER_OPEN, K.IGNORE_COLLISIONS))
    local = evaluate_policy(factory, _eval_cfg("local"))
    remote = evaluate_policy(factory, _eval_cfg("ray", cluster))
    assert _outcomes(local) == _outcomes(remote)
    successes = [r["success"] for r in local["episodes"]]
    assert any(successes) and not all(successes)  # mixed outcomes, so equality says something
    assert remote["engine"] == "ray" and remote["episodes_per_second"] > 0


def test_killed_ray_eval_worker_is_replaced_and_its_episode_counted_as_failed(cluster):
    bad = episode_seeds(4, "phone_on_base", 4)[1]
    res = evaluate_policy(functools.partial(CrashingExpert, bad), _eval_cfg("ray", cluster))
    eps = {(r["task"], r["index"]): r for r in res["episodes"]}
    assert len(eps) == 8
    failed = eps[("phone_on_base", 1)]
    assert not failed["success"] and "crash" in failed["error"]
    assert all(r["success"] for k, r in eps.items() if k != ("phone_on_base", 1))
    assert res["worker_restarts"] == 1


def test_ray_dagger_rollouts_store_the_local_rows(cluster, tmp_path):
    """Expert-labelled policy rollouts (DAgger) on Ray actors store what local workers store."""
    factory = functools.partial(oracle_mix_factory, FixedPose, (K.POSITION, K.QUATERNION, K.IGNORE_COLLISIONS))
    stats = {}
    for engine in ("local", "ray"):
        cfg = CollectionConfig(tasks=TASKS, demos_per_task=2, out=str(tmp_path / engine), workers=2, seed=5,
                               progress=False, engine=engine, ray_address=cluster if engine == "ray" else None,
                               first_index=10_000, round=0, **SMALL)
        stats[engine] = collect_labelled_rollouts(cfg, factory)
    local, remote = read_metadata(tmp_path / "local"), read_metadata(tmp_path / "ray")
    assert [(e.task, e.index, e.rows, e.source) for e in local.episodes] == \
        [(e.task, e.index, e.rows, e.source) for e in remote.episodes]
    assert {e.source for e in remote.episodes} == {"dagger"} and sum(e.rows for e in remote.episodes) >= 4
    assert remote.checksums == local.checksums  # the same rows, byte for byte
    assert stats["ray"]["on_plan_fraction"] == stats["local"]["on_plan_fraction"]


def test_training_recipe_collects_and_evaluates_on_ray(cluster, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "recipes/bc_multitask.py", f"tasks=[{','.join(TASKS)}]", "demos_per_task=1",
                           "data.image_size=64", "data.nerf_views=2", "data.nerf_image_size=16", "data.augment_every=0",
                           f"data.dir={tmp_path / 'demos'}", "data.engine=ray", "eval.engine=ray",
                           f"ray.address={cluster}", "tokenizer.pretrain_steps=2", "tokenizer.batch_size=2",
                           "train.batch_size=2", "train.steps=2", "train.eval_every=0", "eval.episodes_per_task=1",
                           "eval.generalization_episodes=0", "eval.max_keyframes=3", "progress=false", f"out={out}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "demos" / "collect_stats.json").read_text())["engine"] == "ray"
    ev = json.loads((out / "eval.json").read_text())
    assert len(ev["episodes"]) == 2 and not ev["failed_by_error"]


def test_unreachable_address_fails_fast_and_names_it(tmp_path):
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    t0 = time.time()
    res = subprocess.run([sys.executable, "recipes/evaluate.py", "checkpoint=expert", "tasks=[phone_on_base]",
                          "episodes_per_task=1", "engine=ray", f"ray.address={address}", f"out={tmp_path}",
                          "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert time.time() - t0 < 60
    assert f"ray.address={address!r}" in res.stderr and "ray start --head" in res.stderr, res.stderr[-2000:]
    from nsactor.envs.data.ray_pool import connect

    with pytest.raises(ValueError, match="HOST:PORT"):
        connect("nowhere")


def test_unknown_engine_is_refused_with_the_allowed_values(tmp_path):
    with pytest.raises(ValueError, match="local, ray"):
        collect_demos(CollectionConfig(tasks=TASKS, demos_per_task=1, out=str(tmp_path), engine="dask"))
    with pytest.raises(ValueError, match="local, ray"):
        evaluate_policy(ExpertPolicy, _eval_cfg("spark"))
    shutil.rmtree(tmp_path, ignore_errors=True)
