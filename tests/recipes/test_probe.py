"""Smoke test of the learning-speed harness (recipes/probe.py) with tiny overrides."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEADS = {"trans_1cm", "trans_2cm", "rot_5deg", "rot_10deg", "gripper", "collision"}


def _probe(tmp_path, minutes="0.05", *extra):
    return subprocess.run(
        [sys.executable, "recipes/probe.py", "tasks=[phone_on_base]", f"minutes={minutes}", *extra, "seed=4",
         f"out={tmp_path / 'p.json'}", f"data.root={tmp_path / 'data'}", "demos_per_task=2", "val_demos=1",
         "data.image_size=64", "data.nerf_views=2", "data.nerf_image_size=16", "data.augment_every=0",
         "tokenizer.pretrain_steps=3", "tokenizer.batch_size=4", "train.batch_size=2", "train.warmup_steps=1",
         "train.log_every=1", "train.lr=0.005", "eval.heldout_episodes=1", "eval.workers=1", "eval.max_keyframes=3",
         "progress=false"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_probe_writes_the_documented_json(tmp_path):
    # a step budget (minutes then ignored: 0.0001 min would end the loop after the first step)
    proc = _probe(tmp_path, "0.0001", "steps=5")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    r = json.loads((tmp_path / "p.json").read_text())
    assert r["steps"] == 5 and r["max_steps"] == 5 and r["samples_per_second"] > 0
    for split in ("train", "val"):
        assert HEADS <= set(r[split]), r[split]
        assert all(0.0 <= r[split][k] <= 1.0 for k in HEADS)
    # closed loop on the 2 training demos' own scenes and on 1 held-out seed
    assert set(r["success"]) == {"train_scenes", "heldout"}
    assert r["success"]["train_scenes"]["episodes_per_task"] == 2
    assert r["success"]["heldout"]["episodes_per_task"] == 1
    assert 0.0 <= r["success"]["heldout"]["mean"] <= 1.0
    assert r["history"] and "acc_trans_fine" in r["history"][0]
    assert (tmp_path / "p" / "final.pt").exists()
    run = r["run_config"]  # what ran, beyond the command line's overrides
    assert run["demos_per_task"] == 2 and run["seed"] == 4 and run["data"]["variations_per_scene"] == 1


def test_probe_refuses_a_non_positive_budget(tmp_path):
    proc = _probe(tmp_path, minutes="0")
    assert proc.returncode != 0 and "minutes must be > 0, got 0" in proc.stderr
    proc = _probe(tmp_path, "1", "steps=0")
    assert proc.returncode != 0 and "steps must be a positive integer or null" in proc.stderr and "got 0" in proc.stderr


def test_probe_refuses_held_out_demos_that_would_share_a_paired_training_scene(tmp_path):
    proc = subprocess.run(
        [sys.executable, "recipes/probe.py", "tasks=[turn_tap]", "minutes=0.05", f"out={tmp_path / 'p.json'}",
         f"data.root={tmp_path / 'data'}", "demos_per_task=3", "val_demos=1", "data.variations_per_scene=2",
         "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and "demos_per_task (3) must be a multiple of turn_tap's 2" in proc.stderr
    assert not (tmp_path / "data").exists()  # refused before anything was collected


def test_probe_evaluates_only_scenes_the_training_demos_cover():
    """With variation-paired demos a task's 60 demos cover 30 scenes (each under two instructions): the memorization
    check runs those 30 seeds, not 60 (whose second half the run never saw); unpaired, one scene per demo; a task with
    fewer variations than the pairing pairs fewer demos per scene, and every task's evaluated scenes were trained on."""
    import importlib.util

    from omegaconf import OmegaConf

    spec = importlib.util.spec_from_file_location("probe_recipe", ROOT / "recipes" / "probe.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def cfg(n, m):
        return OmegaConf.create({"demos_per_task": n, "data": {"variations_per_scene": m}})

    slide, phone = "slide_block_to_color_target", "phone_on_base"  # 4 variations / 1
    assert mod.training_scenes(cfg(60, 2), [slide]) == 30
    assert mod.training_scenes(cfg(40, 4), [slide]) == 10
    assert mod.training_scenes(cfg(10, 1), [slide]) == 10
    assert mod.training_scenes(cfg(10, 2), [phone]) == 10  # one variation: no pairing
    assert mod.training_scenes(cfg(20, 2), [slide, phone]) == 10
    assert mod.training_scenes(cfg(5, 2), [slide]) == 3  # demo 4 is scene 2 under its own variation
