"""Train and evaluate NSactor and the ``predictor=none`` ablation with identical data, steps and seeds, and write
one results table with both rows (mean +- std over seeds).

    python recipes/compare.py seeds=[0,1,2] out=runs/compare "overrides=[train.steps=2000]"

Each run is ``recipes/bc_multitask.py`` in ``out/<method>_seed<k>`` (resumable: a finished run is reused);
the demos are shared (same ``data`` settings and demo seed).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import hydra
from nsactor.agents.reporting import bar_chart, results_markdown
from omegaconf import DictConfig

HERE = Path(__file__).resolve().parent


@hydra.main(config_path=".", config_name="compare", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out = Path(cfg.out)
    runs = []
    for method in cfg.methods:
        for seed in cfg.seeds:
            run_dir = out / f"{method}_seed{seed}"
            if not (run_dir / "run.json").exists():
                cmd = [sys.executable, str(HERE / "bc_multitask.py"), f"model.predictor={method}", f"seed={seed}",
                       f"out={run_dir}", "resume=true", *list(cfg.overrides)]
                print("running:", " ".join(cmd[1:]))
                subprocess.run(cmd, check=True)
            runs.append(json.loads((run_dir / "run.json").read_text()))
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(results_markdown(runs, title="NSactor vs the predictor=none ablation"))
    bar_chart(runs, out / "success_per_task.png")
    print((out / "results.md").read_text())


if __name__ == "__main__":
    main()
