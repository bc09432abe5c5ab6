import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_check_experts_writes_report(tmp_path):
    out = tmp_path / "experts.json"
    cmd = [sys.executable, "recipes/check_experts.py", "tasks=[phone_on_base]", "episodes=2", "seed=3",
           f"out={out}", "progress=false"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    r = report["tasks"]["phone_on_base"]
    assert set(r) == {"success_rate", "episodes", "mean_keyframes", "seconds_per_episode"}
    assert r["episodes"] == 2 and 0.0 <= r["success_rate"] <= 1.0 and r["mean_keyframes"] > 0
    assert "phone_on_base" in proc.stdout  # the printed table
