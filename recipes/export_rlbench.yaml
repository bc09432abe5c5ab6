# python recipes/export_rlbench.py src=DIR out=OUT
src: null               # our dataset folder (expert demos)
out: null               # where to write <task>/all_variations/episodes/episode<N>/
tasks: all              # 'all' (every task of the dataset) or a list [a,b]
cameras: [left_shoulder, right_shoulder, overhead, wrist, front]  # RLBench's loader expects all five
workers: 1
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
