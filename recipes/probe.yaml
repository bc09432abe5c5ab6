# python recipes/probe.py tasks=[slide_block_to_color_target] minutes=2 seed=4 out=probe.json
# A learning-speed probe: train a model config for a wall-clock budget, then measure per-head accuracy on held-out
# demos and closed-loop success on the training demos' own scenes and on held-out seeds. Every design change is
# measured with it before it is kept (docs/experiments.md). Model settings: +model.overrides.<field>=<value>, nested
# like NSactorConfig (e.g. +model.overrides.fine.half_size=0.2, +model.overrides.heads.pool=max).
tasks: [slide_block_to_color_target]  # a list, 'train' (the ten paper tasks) or 'all'
minutes: 2                    # wall-clock budget of the training loop (demo collection and evaluation excluded)
steps: null                   # a budget of training steps instead (the cosine schedule over steps; minutes ignored):
                              # runs on hosts of different speed compare at equal steps
seed: 0                       # training seed (model init, sampling, augmentation)
out: probe.json               # the result JSON; the checkpoint goes beside it (<out stem>.pt)
demos_per_task: 10            # training demos per task (the first ones of the demo seed, as bc_multitask's)
val_demos: 3                  # held-out demos per task (the next indices), for the accuracies in "val"
threads: 2
progress: true

data:                         # -> nsactor.agents.training.make_dataset (the same folder as bc_multitask's)
  dir: null
  root: data
  seed: 0
  workers: 2
  cameras: [front]
  image_size: 128
  nerf_views: auto            # auto: the extra views only when the model's rendering loss is on
  nerf_image_size: 64
  augment_every: auto         # auto: PerAct's augmentation frames only when train.use_augmentation_frames
  perturb:                    # DART noise of the demos (bc_multitask.yaml documents it)
    translation_m: 0.0
    rotation_deg: 0.0
    probability: 1.0
  variations_per_scene: 1     # variation-paired demos (bc_multitask.yaml documents it)

tokenizer:                    # -> nsactor.agents.training.make_tokenizer (predictor=var only)
  checkpoint: null            # default: <out stem>.tokenizer.pt, pretrained on the training demos if missing
  var_checkpoint: null
  pretrain_steps: 300
  batch_size: 32
  lr: 1.0e-3
  max_maps: 2048

model:
  preset: cpu
  predictor: var
  overrides: {}               # nested NSactorConfig fields

train:
  batch_size: 8
  optimizer: lamb             # lamb (PerAct, GNFactor, the paper) | adamw
  lr: 2.0e-2                  # LAMB relative step (docs/experiments.md rows R1-B)
  lr_schedule: cosine         # over the wall-clock budget
  warmup_steps: 100
  weight_decay: 1.0e-6
  task_uniform: true
  se3_augmentation: true
  se3_yaw_deg: 45.0           # bc_multitask.yaml documents it
  se3_canonical_yaw: false    # bc_multitask.yaml documents it
  use_augmentation_frames: false  # PerAct demo-augmentation rows off: closed loop never sees them (experiments M1)
  log_every: 100
  dagger:                     # DAgger rounds at fractions of the wall-clock budget (bc_multitask.yaml documents it);
    rounds: 0                 # the rollouts pause the training clock
    episodes_per_task: 0
    start: 0.5
    ratio: 0.5
    seeds_per_task: 1000
    tcp_m: 0.04
    tcp_deg: 20.0
    replan: false
    replan_limit: 0

eval:
  train_scenes: true          # closed loop on the training demos' own scenes (seed = data.seed; with data pairing the
                              # demos_per_task / variations_per_scene scenes trained on, each under its own variation)
  heldout_episodes: 10        # per task, on held-out seeds
  heldout_seed: 1000
  workers: 2
  max_keyframes: 25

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
