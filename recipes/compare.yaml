# python recipes/compare.py seeds=[0,1,2] out=runs/compare [any bc_multitask override, e.g. train.steps=500]
methods: [var, none]      # model.predictor of each row: NSactor and the GNFactor-like ablation
seeds: [0]
out: runs/compare
overrides: []             # extra bc_multitask overrides applied to every run, e.g. ['train.steps=500']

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
