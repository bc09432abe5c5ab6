"""Write our demos in the RLBench / PerAct layout, for RLBench users' tools (and as fixtures for our importer).

    python recipes/export_rlbench.py src=DIR out=OUT [tasks=[a,b]] [cameras=[front,...]] [workers=2]

Each expert demo of dataset DIR is re-simulated from its scene seed, every 50 ms frame is rendered on RLBench's five
cameras, and the re-simulated keyframes are checked against the stored rows (``nsactor/envs/data/rlbench_export.py``).
Writes ``OUT/<task>/all_variations/episodes/episode<N>/`` (pickle, descriptions, variation, PNGs) and
``OUT/export.json``. Resumable: complete episode folders are kept.
"""

from __future__ import annotations

from nsactor.agents.cli import recipe_main
from nsactor.envs.data.rlbench_export import ExportConfig, export_rlbench
from omegaconf import DictConfig, OmegaConf


@recipe_main("export_rlbench")
def main(cfg: DictConfig) -> None:
    if not cfg.src or not cfg.out:
        raise SystemExit("export_rlbench: src=DIR (our dataset) and out=DIR (the RLBench folder to write) are required")
    tasks = OmegaConf.to_container(cfg.tasks) if cfg.tasks not in (None, "all") else None
    if isinstance(tasks, str):
        tasks = [tasks]
    res = export_rlbench(ExportConfig(src=str(cfg.src), out=str(cfg.out), tasks=tasks, cameras=tuple(cfg.cameras),
                                      workers=int(cfg.workers), progress=bool(cfg.progress)))
    print(f"exported {res['exported']} episodes in {res['seconds']:.1f} s ({res['episodes_per_second']:.2f} "
          f"episodes/s); {len(res['episodes'])} in {cfg.out}, {len(res['skipped'])} skipped (not expert demos)")


if __name__ == "__main__":
    main()
