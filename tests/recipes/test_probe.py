"""Smoke test of the learning-speed harness (recipes/probe.py) with tiny overrides."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEADS = {"trans_1cm", "trans_2cm", "rot_5deg", "rot_10deg", "gripper", "collision"}


def _probe(tmp_path, minutes="0.05"):
    return subprocess.run(
        [sys.executable, "recipes/probe.py", "tasks=[phone_on_base]", f"minutes={minutes}", "seed=4",
         f"out={tmp_path / 'p.json'}", f"data.root={tmp_path / 'data'}", "demos_per_task=2", "val_demos=1",
         "data.image_size=64", "data.nerf_views=2", "data.nerf_image_size=16", "data.augment_every=0",
         "tokenizer.pretrain_steps=3", "tokenizer.batch_size=4", "train.batch_size=2", "train.warmup_steps=1",
         "train.log_every=1", "train.lr=0.005", "eval.heldout_episodes=1", "eval.workers=1", "progress=false"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_probe_writes_the_documented_json(tmp_path):
    proc = _probe(tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    r = json.loads((tmp_path / "p.json").read_text())
    assert r["steps"] >= 1 and r["samples_per_second"] > 0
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


def test_probe_refuses_a_non_positive_budget(tmp_path):
    proc = _probe(tmp_path, minutes="0")
    assert proc.returncode != 0 and "minutes must be > 0, got 0" in proc.stderr


def test_probe_refuses_held_out_demos_that_would_share_a_paired_training_scene(tmp_path):
    proc = subprocess.run(
        [sys.executable, "recipes/probe.py", "tasks=[turn_tap]", "minutes=0.05", f"out={tmp_path / 'p.json'}",
         f"data.root={tmp_path / 'data'}", "demos_per_task=3", "val_demos=1", "data.variations_per_scene=2",
         "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and "demos_per_task (3) must be a multiple of turn_tap's 2" in proc.stderr
    assert not (tmp_path / "data").exists()  # refused before anything was collected
