"""Import RLBench / PerAct-format demos (RLBench's dataset generator's files) into our dataset format, without
RLBench, PyRep or CoppeliaSim installed.

    python recipes/import_rlbench.py src=DIR tasks=[open_drawer,close_jar] cameras=[front] out=OUT workers=2
    python recipes/bc_multitask.py data.dir=OUT            # train on it (closed loop only for tasks in our suite)

``src`` holds task folders in PerAct's layout (``<task>/all_variations/episodes/episode<N>``) or upstream RLBench's
(``<task>/variation<V>/episodes/episode<N>``, symlinks followed). Keyframes are PerAct's heuristic, labels PerAct's
targets (``nsactor/envs/data/rlbench_import.py``). Resumable: a re-run into OUT imports only what is missing. A bad
episode stops the import with an error naming its file; ``skip_bad=true`` goes on and lists it in
``OUT/import.json`` (per episode: source folder, frames, keyframe indices, variation, instruction).
"""

from __future__ import annotations

from nsactor.agents.cli import recipe_main
from nsactor.envs.data.rlbench_import import ImportConfig, import_rlbench
from omegaconf import DictConfig, OmegaConf


@recipe_main("import_rlbench")
def main(cfg: DictConfig) -> None:
    if not cfg.src or not cfg.out:
        raise SystemExit("import_rlbench: src=DIR (RLBench data) and out=DIR (the dataset to write) are required")
    tasks = OmegaConf.to_container(cfg.tasks) if cfg.tasks not in (None, "all") else None
    if isinstance(tasks, str):
        tasks = [tasks]
    res = import_rlbench(ImportConfig(
        src=str(cfg.src), out=str(cfg.out), tasks=tasks, cameras=tuple(cfg.cameras), workers=int(cfg.workers),
        skip_bad=bool(cfg.skip_bad), augment_every=int(cfg.augment_every), episode_length=int(cfg.episode_length),
        labels=str(cfg.labels), progress=bool(cfg.progress)))
    print(f"imported {res['imported']} episodes ({res['rows_added']} rows) in {res['seconds']:.1f} s "
          f"({res['episodes_per_second']:.2f} episodes/s, {res['workers']} workers); {len(res['episodes'])} in "
          f"{cfg.out}, {len(res['skipped'])} skipped" + "".join(f"\n  skipped {s['episode']}: {s['reason']}"
                                                            for s in res["skipped"]))


if __name__ == "__main__":
    main()
