"""Where the next-scale branch's signal goes, for a trained NSactor checkpoint (``predictor=var``).

    python recipes/branch_signal.py checkpoint=runs/bc_multitask/checkpoints/final.pt data.dir=DIR \\
        instructions=["put the phone on the base","slide the block to blue target"] out=branch_signal.json

On the keyframe rows of the dataset (``episodes``: a per-task index range, default all): ``|v_ns| / |v|``, the
transformer's token accuracy, and how much ``v_ns``, ``v`` and the greedy action change when each row's instruction
is replaced by each of ``instructions`` (``agents/training.py: branch_signal``).
"""

from __future__ import annotations

import json

from nsactor.agents.cli import recipe_main
from nsactor.agents.diagnostics import branch_signal
from nsactor.agents.training import load_policy
from nsactor.envs.data import load_demos
from nsactor.envs.data.io import atomic_write_json
from omegaconf import DictConfig, OmegaConf


@recipe_main("branch_signal")
def main(cfg: DictConfig) -> None:
    if not cfg.checkpoint or not cfg.data.dir:
        raise SystemExit("branch_signal: checkpoint=PATH and data.dir=DIR are required")
    episodes = range(*cfg.episodes) if cfg.episodes else None
    data = load_demos(cfg.data.dir, keyframes_only=True, episodes=episodes, verify=False,
                      tasks=OmegaConf.to_container(cfg.tasks) if cfg.tasks else None)
    res = branch_signal(load_policy(str(cfg.checkpoint)), data, [str(t) for t in cfg.instructions])
    res |= {"checkpoint": str(cfg.checkpoint), "data": str(cfg.data.dir)}
    print(json.dumps(res, indent=1))
    if cfg.out:
        atomic_write_json(cfg.out, res)


if __name__ == "__main__":
    main()
