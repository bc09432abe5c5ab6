# python recipes/import_rlbench.py src=DIR tasks=[open_drawer] cameras=[front] out=OUT workers=2
src: null               # RLBench data: <src>/<task>/all_variations/episodes/episode<N>/ (or variation<V>/...)
out: null               # our dataset folder (created; a re-run continues it)
tasks: all              # 'all' (every task folder in src) or a list [a,b]
cameras: [front]        # RLBench cameras to store (GNFactor/NSactor: front; PerAct: front, left/right_shoulder, wrist)
workers: 2
skip_bad: false         # true: go on past a bad episode and list it in out/import.json
augment_every: 0        # PerAct demo augmentation rows (PerAct: 10); 0 = keyframe rows only
episode_length: 25      # PerAct's time feature in proprio (GNFactor: 15)
labels: auto            # auto: our exports' commanded keyframes where present, else PerAct's reached poses | reached
progress: true

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
defaults:
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
