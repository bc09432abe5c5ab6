import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]


def test_render_tasks_writes_a_picture_per_task_and_a_contact_sheet(tmp_path):
    cmd = [sys.executable, "recipes/render_tasks.py", "tasks=[phone_on_base,turn_tap]", "image_size=64",
           f"out={tmp_path}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("phone_on_base", "turn_tap"):
        img = np.asarray(Image.open(tmp_path / f"{name}.png"))
        assert img.shape == (64, 64, 3) and img.std() > 10  # a real scene, not a blank frame
    a = np.asarray(Image.open(tmp_path / "phone_on_base.png")).astype(float)
    b = np.asarray(Image.open(tmp_path / "turn_tap.png")).astype(float)
    assert np.abs(a - b).mean() > 1  # different tasks look different
    assert (tmp_path / "suite.png").stat().st_size > 1000
