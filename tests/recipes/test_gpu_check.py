"""The GPU check recipe, dry-run on the CPU with tiny settings (the figures it records on a GPU are in design.md)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_gpu_check_dry_run_on_cpu_writes_its_report(tmp_path):
    out = tmp_path / "gpu.json"
    proc = subprocess.run([sys.executable, "recipes/gpu_check.py", "device=cpu", "presets=[cpu]", "steps=3", "warmup=1",
                           "batch_size.cpu=2", f"out={out}"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads(out.read_text())
    r = rep["presets"]["cpu"]
    assert rep["device"] == "cpu" and r["batch_size"] == 2 and r["steps"] == 3
    assert r["step_ms_median"] > 0 and r["infer_ms_batch1"] > 0 and r["params_trainable"] < r["params"]
    assert r["loss_first"] > 0 and r["loss_last"] > 0
