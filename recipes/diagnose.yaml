# python recipes/diagnose.py checkpoint=PATH tasks=[slide_block_to_color_target] episodes=10 out=diagnose
checkpoint: ???       # a training checkpoint (bc_multitask's checkpoints/final.pt, a probe's <out>/final.pt)
tasks: null           # null: the checkpoint's training tasks; or a list / 'train' / a name
episodes: 10          # training demos per task (their own scenes, first indices first)
data_dir: null        # null: the demos the checkpoint was trained on (from its run config); demos collected on other
                      # seeds (collect_demos.py seed=1000 ...) diagnose held-out scenes
max_keyframes: 25
threads: 2
instruction_swaps: 3  # per recorded keyframe, predict again under up to this many of the task's other instructions
out: diagnose         # diagnose.json and diagnose.png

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
