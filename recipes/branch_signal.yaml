# python recipes/branch_signal.py checkpoint=PATH data.dir=DIR instructions=["...","..."] out=branch_signal.json
checkpoint: null        # a bc_multitask / probe training checkpoint with predictor=var
data:
  dir: null             # a dataset (our demos or an imported one)
tasks: null             # a list to restrict the rows, null = every task of the dataset
episodes: null          # [start, stop): per-task episode indices, null = all
instructions:           # each row is also run with each of these in place of its own instruction
  - put the phone on the base
  - slide the block to blue target
out: null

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
