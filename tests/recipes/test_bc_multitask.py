"""Recipe smoke tests with tiny overrides: the full pipeline, resume after a kill, checkpoint integrity, rerun."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from nsactor.agents.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from nsactor.agents.reporting import read_csv_logger, with_end_point
from nsactor.agents.rerun_viz import rrd_entities

ROOT = Path(__file__).resolve().parents[2]
TASKS = "tasks=[phone_on_base,slide_block_to_color_target]"
SMALL = ["demos_per_task=2", "data.image_size=64", "data.nerf_views=3", "data.nerf_image_size=16",
         "data.augment_every=0", "tokenizer.pretrain_steps=5", "tokenizer.batch_size=8", "progress=false",
         "train.batch_size=4", "train.warmup_steps=2", "data.variations_per_scene=2",  # slide: one scene, 2 variations
         "eval.max_keyframes=3"]  # an untrained policy fails: 3 keyframes per episode instead of 25 keep episodes short


def _run(args, timeout=600, env=None):
    proc = subprocess.run([sys.executable, "recipes/bc_multitask.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="module")
def data_dir(small_demos):
    return small_demos


def test_smoke_full_pipeline_with_reports_and_rerun(tmp_path, data_dir):
    out = tmp_path / "run"
    proc = _run([TASKS, *SMALL, f"data.dir={data_dir}", f"out={out}", "train.steps=4", "train.log_every=2",
                 "train.checkpoint_every=2", "train.eval_every=0", "eval.episodes_per_task=1", "eval.workers=2",
                 "eval.generalization_episodes=1", "rerun=save", "train.dagger.rounds=1",
                 "train.dagger.episodes_per_task=1", "train.dagger.start=0.5"])
    assert "eval episodes" not in proc.stdout + proc.stderr  # progress=false reaches the evaluations too
    # one DAgger round at step 2: the policy's on-plan states with the expert's labels, appended and sampled
    run = json.loads((out / "run.json").read_text())
    (rnd,) = run["dagger"]["rounds"]
    assert rnd["round"] == 0 and rnd["episodes"] == 2 and rnd["rows"] >= 2  # at least each scene's first state
    assert 0 < rnd["on_plan_fraction"] <= 1
    from nsactor.envs.data import read_metadata

    meta = read_metadata(out / "dagger")
    assert {(e.source, e.round) for e in meta.episodes} == {("dagger", 0)} and len(meta.episodes) == 2
    assert sum(e.rows for e in meta.episodes) == rnd["rows"]
    # the closed-loop diagnosis of the final checkpoint on its own training demos; the second task of the dataset,
    # so its rows do not start at the dataset's first row
    diag = subprocess.run([sys.executable, "recipes/diagnose.py", f"checkpoint={out / 'checkpoints' / 'final.pt'}",
                           "tasks=[slide_block_to_color_target]", "episodes=1", "max_keyframes=3",
                           f"out={tmp_path / 'diag'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert diag.returncode == 0, diag.stderr[-3000:]
    report = json.loads((tmp_path / "diag" / "diagnose.json").read_text())
    (ep,) = report["episodes"]
    assert ep["task"] == "slide_block_to_color_target" and ep["index"] == 0 and 1 <= ep["keyframes"] <= 3
    first = ep["steps"][0]
    assert first["on_plan"] and first["rgb_diff"] < 1.0 and first["gripper_dist_cm"] < 0.1  # the demo's own scene
    # the stored depth is quantized (mm), so a 4-step model's flat heatmap may pick another voxel on the recorded copy:
    # the observations are compared, not the predictions
    assert first["depth_diff_cm"] < 0.1
    assert set(report["tasks"]["slide_block_to_color_target"]) >= {"success", "off_plan", "trans_err_recorded_cm",
                                                     "trans_err_closed_cm", "variation_confused_fraction"}
    assert 0 <= report["tasks"]["slide_block_to_color_target"]["variation_confused_fraction"] <= 1
    assert first["other_variation_cm"] > 0  # another colour's target is elsewhere on the table
    assert (tmp_path / "diag" / "diagnose.png").stat().st_size > 1000
    assert len(first["trans_err_closed_xyz_cm"]) == 3
    # the demo label nearest each recorded prediction, and the per-task share of steps predicted at another's target
    rec_steps = [s for s in ep["steps"] if "trans_err_recorded_cm" in s]
    assert all(0 <= s["nearest_label_k"] < ep["demo_keyframes"] and s["nearest_label_cm"] <= s["trans_err_recorded_cm"]
               + 0.01 for s in rec_steps)
    confused = report["tasks"]["slide_block_to_color_target"]["step_confused_fraction"]
    assert abs(confused - sum(s["trans_err_recorded_cm"] > 4 and s["nearest_label_k"] != s["k"]
                              for s in rec_steps) / len(rec_steps)) < 1e-3
    # the paired slide demos hold two instructions: every recorded keyframe is also predicted under the other one
    assert all(len(s["instruction_swap_cm"]) == 1 and s["instruction_swap_cm"][0] >= 0 for s in ep["steps"]
               if "trans_err_recorded_cm" in s)
    slide = report["tasks"]["slide_block_to_color_target"]
    assert 0 <= slide["instruction_ignored_fraction"] <= 1
    sep = slide["condition_separation"]  # two slide instructions: different embeddings, conditions, FiLM
    assert len(set(sep["instructions"])) == 2 and sep["embedding"] > 0.05 and sep["condition"] > 0 and sep["film"] >= 0
    # a checkpoint decodes as saved (the default's local_mean) unless evaluate.py's translation_decode overrides it
    from nsactor.agents.training import load_policy

    final = str(out / "checkpoints" / "final.pt")
    assert load_policy(final).module[1].cfg.translation_decode == "local_mean"
    assert load_policy(final, translation_decode="argmax").module[1].cfg.translation_decode == "argmax"
    with pytest.raises(ValueError, match="translation_decode must be one of"):
        load_policy(final, translation_decode="mean")
    ev = json.loads((out / "eval.json").read_text())
    assert {"checkpoint", "seed", "tasks", "mean_success", "episodes_per_second"} <= set(ev)
    for t in ("phone_on_base", "slide_block_to_color_target"):
        r = ev["tasks"][t]
        assert set(r) == {"success_rate", "episodes", "mean_keyframes"} and r["episodes"] == 1
    assert ev["episodes_per_second"] > 0 and 0 <= ev["mean_success"] <= 1
    assert ev["timings"]["step_ms"] > 0  # compare.py time_ratio=runs reads it here
    assert len(ev["generalization"]) == 4  # Table III variants
    md = (out / "results.md").read_text()
    assert "Table I" in md and "Table II" in md and "Table III" in md and "2 demos per task" in md
    for png in ("success_per_task.png", "training_losses.png", "training_accuracy.png"):
        assert (out / png).stat().st_size > 1000
    assert (out / "checkpoints" / "final.pt").exists() and (out / "checkpoints" / "last.pt").exists()
    assert "Table I" in proc.stdout  # the success table is printed
    rrds = sorted((out / "rerun").glob("*.rrd"))
    assert len(rrds) == 2 + 4
    entities = rrd_entities(rrds[0])
    for e in ("/world/cameras/front/rgb", "/world/cameras/front/depth", "/world/points/front", "/world/voxels",
              "/world/q_trans_top", "/world/q_trans_fine_top", "/world/fine_box", "/world/gripper/predicted",
              "/world/gripper/expert", "/instruction", "/outcome"):
        assert e in entities, (e, sorted(entities))


def test_killed_training_resumes_where_it_stopped(tmp_path, data_dir):
    out = tmp_path / "run"
    args = [TASKS, *SMALL, f"data.dir={data_dir}", f"out={out}", "train.steps=60", "train.log_every=1",
            "train.checkpoint_every=10", "train.eval_every=0", "eval.episodes_per_task=0", "train.lr=0.005",
            "model.overrides.lang_norm=whiten"]  # the whitening's buffers must come back on resume
    proc = subprocess.Popen([sys.executable, "recipes/bc_multitask.py", *args], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last = out / "checkpoints" / "last.pt"
    loss_csv = out / "logs"
    deadline = time.time() + 420
    killed_at = None
    try:
        while time.time() < deadline and proc.poll() is None:
            if last.exists():
                try:
                    step = int(load_checkpoint(last)["step"])
                except CheckpointError:  # being replaced right now
                    step = 0
                logged = max((s for s, _ in read_csv_logger(loss_csv).get("train/loss", [])), default=0)
                # kill between two checkpoints, after the killed run logged a few steps past the last one
                if step >= 20 and step + 2 <= logged and logged % 10 <= 7:
                    proc.send_signal(signal.SIGKILL)
                    killed_at = logged
                    break
            time.sleep(0.1)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed_at is not None, f"run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    saved = load_checkpoint(last)
    s = int(saved["step"])
    assert 20 <= s < killed_at < 60
    before = dict(read_csv_logger(loss_csv)["train/loss"])
    assert s + 1 in before  # the killed run's own loss one step after its last checkpoint
    _run([*args, "resume=true"])
    final = load_checkpoint(out / "checkpoints" / "final.pt")
    assert final["step"] == 60
    def whitening(ck, name):
        (value,) = [v for k, v in ck["loss_state"].items() if k.endswith("lang_norm." + name)]
        return value

    assert int(whitening(final, "fitted_on")) >= 2  # fitted on the tasks' instructions
    assert torch.equal(whitening(final, "W_LL"), whitening(saved, "W_LL"))
    series = read_csv_logger(loss_csv)["train/loss"]
    steps = [k for k, _ in series]
    assert max(steps) == 60 and set(range(s + 1, 61)) <= set(steps)
    again = [v for k, v in series if k == s + 1]
    assert len(again) == 2, again  # once from the killed run, once from the resumed run
    # model, optimizer, RNG and sampler state all came back: the resumed run repeats the killed run's step exactly
    assert again[0] == pytest.approx(again[1], rel=1e-4), (again, s)
    assert again[1] < 0.95 * before[1], (before[1], again)  # and it starts from trained weights, not from scratch


def test_corrupted_checkpoint_gives_a_clear_error(tmp_path):
    good = tmp_path / "good.pt"
    save_checkpoint(good, {"step": 3, "weights": torch.ones(2)})
    assert load_checkpoint(good)["step"] == 3
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    rng = random.Random(0)  # seeded: random bytes make the unpickler fail in many ways (IndexError, KeyError, ...)
    for _ in range(200):
        garbage.write_bytes(rng.randbytes(256))
        with pytest.raises(CheckpointError, match="garbage.pt"):
            load_checkpoint(garbage)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_loading_never_unpickles_arbitrary_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format_version": 1, "payload": _Evil()}, path)
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(path)


def test_a_wall_clock_budget_stops_early_and_the_report_states_the_steps_run(tmp_path, data_dir):
    out = tmp_path / "run"
    _run([TASKS, *SMALL, f"data.dir={data_dir}", f"out={out}", "train.steps=100000", "train.minutes=0.01",
          "train.checkpoint_every=1000", "train.eval_every=0", "eval.episodes_per_task=0"])
    run = json.loads((out / "run.json").read_text())
    timings = json.loads((out / "eval.json").read_text())["timings"]
    # 0.6 s of training: far fewer than the step limit, and the tables say how many ran, not the limit
    assert 1 <= run["steps"] == timings["steps"] < 100000 and run["steps_limit"] == 100000
    assert run["minutes"] == pytest.approx(0.01)
    text = (out / "results.md").read_text()
    assert f"{run['steps']} training steps" in text and "100000 training steps" not in text


def test_the_success_curve_evaluates_at_training_minutes_on_every_seed_once(tmp_path, data_dir):
    out = tmp_path / "run"
    args = [TASKS, *SMALL, f"data.dir={data_dir}", f"out={out}", "train.steps=12", "train.minutes=null",
            "train.eval_minutes=[0.0001]", "eval.curve_seeds=[1000,2000]", "train.checkpoint_every=1000",
            "train.eval_every=0", "eval.episodes_per_task=1", "eval.generalization=false"]
    _run(args)
    run = json.loads((out / "run.json").read_text())
    mark, end = run["curve"]
    # the mark is evaluated at its first step past 0.006 s of the clock, the end at the last step, on both seeds
    assert 1 <= mark["step"] < end["step"] == 12 and mark["checkpoint"] == "minutes_0.0001.pt"
    assert (out / "checkpoints" / "minutes_0.0001.pt").exists() and end["checkpoint"] == "final.pt"
    for point in (mark, end):
        assert set(point["seeds"]) == {"1000", "2000"}
        assert set(point["seeds"]["1000"]["tasks"]) == {"phone_on_base", "slide_block_to_color_target"}
        assert point["mean_success"] == pytest.approx(np.mean([v["mean_success"] for v in point["seeds"].values()]))
    # the end point is at the training loop's clock, not counting the final evaluation that follows it
    ev = json.loads((out / "eval.json").read_text())
    assert end["minutes"] == pytest.approx(ev["timings"]["train_clock_s"] / 60.0)
    # the final's seed is the recipe's own final evaluation, not a second one
    assert end["seeds"]["1000"]["mean_success"] == ev["mean_success"]
    assert (out / "success_vs_minutes.png").stat().st_size > 0
    assert "Success against training minutes" in (out / "results.md").read_text()


def test_a_resumed_finished_run_replaces_its_curve_end_point_instead_of_adding_one():
    mark, end = {"checkpoint": "minutes_60.pt", "minutes": 60.0}, {"checkpoint": "final.pt", "minutes": 240.0}
    again = {"checkpoint": "final.pt", "minutes": 240.0, "mean_success": 0.8}
    assert with_end_point([mark], end) == [mark, end]
    assert with_end_point([mark, end], again) == [mark, again]


def test_a_negative_curve_minute_is_refused_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "recipes/bc_multitask.py", f"out={tmp_path}", "train.eval_minutes=[-1]"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
        "error: train.eval_minutes must be positive training-clock minutes, got [-1.0]"]


def test_a_curve_without_evaluation_episodes_is_refused_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "recipes/bc_multitask.py", f"out={tmp_path}", "train.eval_minutes=[60]",
                           "eval.episodes_per_task=0"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines() == [
        "error: train.eval_minutes [60.0] needs eval.episodes_per_task > 0, got 0"]


def test_the_four_hour_config_is_the_default_with_the_seeds_protocol():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
        four, hour = compose("bc_multitask_4h"), compose("bc_multitask")
    assert four.demos_per_task == 50 and four.train.minutes == 240 and list(four.train.eval_minutes) == [60, 120]
    assert list(four.eval.curve_seeds) == [1000, 2000] and four.eval.episodes_per_task == 25
    assert four.model == hour.model and four.train.lr == hour.train.lr / 2 and four.data == hour.data


def _diagnose_recipe():
    """The analysis library ``recipes/diagnose.py`` runs."""
    from nsactor.agents import diagnostics

    return diagnostics


def test_diagnose_grasp_rotation_error_forgives_the_parallel_jaw_flip_only():
    """A prediction on the other side of the canonical fold (yaw -88 for a label at 88, both top-down) is 176 degrees
    off as Euler angles but 4 degrees as a grasp; a real yaw miss or a tilt of the approach axis is not forgiven."""
    from nsactor.envs.geometry import quat_multiply

    mod = _diagnose_recipe()

    def top_down(yaw_deg, tilt_deg=0.0):
        y, t = np.radians(yaw_deg) / 2, np.radians(tilt_deg) / 2
        q = quat_multiply(np.array([np.cos(y), 0.0, 0.0, np.sin(y)]), np.array([0.0, 1.0, 0.0, 0.0]))
        return torch.from_numpy(quat_multiply(q, np.array([np.cos(t), np.sin(t), 0.0, 0.0])))

    label = top_down(88.0)
    assert abs(mod._rot_err(top_down(-88.0), label) - 176.0) < 0.5
    assert abs(mod.grasp_rot_err(top_down(-88.0), label) - 4.0) < 0.1
    assert abs(mod.grasp_rot_err(top_down(58.0), label) - 30.0) < 0.1
    assert abs(mod.grasp_rot_err(top_down(88.0, tilt_deg=25.0), label) - 25.0) < 0.1


def test_diagnose_uses_only_the_demos_the_run_trained_on():
    """A folder may hold more demos than the run trained on (a 20-demo run's folder reused by a 10-demo run): the
    diagnosis, and the instructions it swaps in, come from the first ``demos_per_task`` expert demos only."""
    from types import SimpleNamespace as E

    mod = _diagnose_recipe()
    eps = [E(task="t", index=i, source="expert", instruction=f"v{i % 3}") for i in range(4)]
    eps += [E(task="t", index=0, source="dagger", instruction="v9")]
    kept = mod.training_demos(eps, 2)
    assert [e.index for e in kept] == [0, 1] and {e.instruction for e in kept} == {"v0", "v1"}


def test_diagnose_counts_a_miss_at_another_variations_target():
    """A recorded prediction > 4 cm off that lands nearer a target the expert has under another variation of the
    scene than any of the demo's own labels counts as a variation confused (the instruction not read); a miss nearer
    its own labels, or a precise one, does not."""
    mod = _diagnose_recipe()

    def step(k, err, nearest, other):
        return {"k": k, "trans_err_recorded_cm": err, "nearest_label_k": k, "nearest_label_cm": nearest,
                "other_variation_cm": other}

    steps = [step(0, 26.0, 26.0, 0.8), step(1, 9.0, 9.0, 20.0), step(0, 1.0, 1.0, 0.5), step(1, 1.2, 1.2, 26.0)]
    out = mod.confusion_summary(steps)
    assert out["variation_confused_fraction"] == 0.25 and out["step_confused_fraction"] == 0.0
    assert "variation_confused_fraction" not in mod.confusion_summary(
        [{k: v for k, v in s.items() if k != "other_variation_cm"} for s in steps])  # one variation: not measured
    # a miss at another step's label that another variation shares (a tie): a step confusion, counted apart as both
    tie = {"k": 0, "trans_err_recorded_cm": 15.0, "nearest_label_k": 2, "nearest_label_cm": 3.0,
           "other_variation_cm": 3.0}
    out = mod.confusion_summary(steps + [tie])
    assert out["step_confused_fraction"] == 0.2 and out["step_or_variation_fraction"] == 0.2
    assert out["variation_confused_fraction"] == 0.2  # the tie is not read as the instruction ignored


def test_diagnose_finds_other_variations_targets_on_the_demos_own_scene():
    """The other variations' expert targets come from the demo's placed scene: slide's blue and yellow paths share
    two push starts, so one of each demo's labels is another variation's target exactly. A reset under another
    variation offset re-places the scene until that variation's plan is feasible (held-out scene 3 of seed 1000
    moved by 23.5 cm, measured), so it must not be where those targets come from; the env stays on the demo's scene."""
    from nsactor.envs import make_env
    from nsactor.envs.seeding import episode_seeds

    mod = _diagnose_recipe()
    task = "slide_block_to_color_target"
    env = make_env(task, cameras=("front",), image_size=32, nerf_views=0)
    try:
        seed = int(episode_seeds(1000, task, 4)[3])
        env.reset_scene(seed)
        assert env.task.variation_names[env.variation] in ("blue", "yellow")
        base = env.sim.body_pose(env.task.BASE)[0].copy()
        own_N3 = torch.tensor(np.stack([kf.position for kf in env.expert_plan]), dtype=torch.float32)
        others_M3 = mod.other_variation_labels(env)
        assert others_M3.shape == (2 + 2 + 5, 3)  # the three other colours' paths: 2, 2 and 5 pushes
        gap_N = torch.cdist(own_N3, others_M3).min(dim=1).values
        assert gap_N[0] < 1e-5 and gap_N[2] < 1e-5 and gap_N[1] > 0.05  # first and third push starts shared
        assert np.allclose(env.sim.body_pose(env.task.BASE)[0], base)
        assert env.task.variation == env.variation
    finally:
        env.close()
