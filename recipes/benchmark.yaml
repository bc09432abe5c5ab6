# python recipes/benchmark.py suite=sim out=bench_sim.json
suite: sim            # sim | model | all (sim + model) | rlbench | compile
out: null
seed: 0
sim:
  tasks: all          # per-task render / execution timings (the worst task is reported too)
  episodes_per_task: 3
  render_repeats: 30
  accuracy_goals: 200
  image_size: 128
  nerf_views: 19
model:
  batch_size: 8         # the default training batch of bc_multitask
  repeats: 10           # alternating rounds (2 training steps / 4 inferences per model each); medians
  paper_forward: true  # one no-grad paper-preset forward at batch 1 on the CPU (tens of seconds, several GB)
  overrides: {}         # nested cpu-preset overrides as in bc_multitask's model.overrides (both NSactor and the
                        # ablation), e.g. +model.overrides.map_size=8 (with the tokenizer's and transformer's scales)
compile:                # torch.compile of the whole training step (the loss module: forward and backward) vs eager
  batch_size: 8
  repeats: 6            # alternating rounds of 2 steps each; medians
  warm_calls: 3         # compiled steps counted as compile time (the first ones recompile as guards settle)
  mode: null            # torch.compile mode: null (default) | reduce-overhead | max-autotune
  overrides: {}
rlbench:                # the RLBench data path: collect -> export (5 cameras) -> import
  src: null             # an existing RLBench folder: import it only
  tasks: [slide_block_to_color_target, phone_on_base]
  demos_per_task: 10
  image_size: 128       # RLBench's and PerAct's
  export_workers: 1
  import_workers: [1, 2]
  cameras: [front]      # imported cameras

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
