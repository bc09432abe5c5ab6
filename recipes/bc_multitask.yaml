# python recipes/bc_multitask.py                       (the embedded default: <= 60 min on a 2-core CPU)
# python recipes/bc_multitask.py model.predictor=none  (the GNFactor-like ablation, same data/steps/seeds)
seed: 0
out: runs/bc_multitask        # run folder: checkpoints, logs, eval.json, results.md, PNGs, rerun files
resume: false                 # continue a killed run from out/checkpoints/last.pt
tasks: train                  # training tasks: 'train' = the ten paper tasks
demos_per_task: 50            # 25 scenes x 2 variations (data.variations_per_scene), the paper's count: at 14,000 steps
                              # the mean of 20 demos (60.0 against 60.5%), drag 31 against 16%, Table III 56 against 43% (D50-14)
progress: true
threads: 2                    # torch threads for training

data:                         # -> nsactor.agents.training.make_dataset
  dir: null                   # default: <root>/demos_<hash of this group, tasks and seed>
  root: data
  seed: 0                     # demo scenes (fixed across training seeds, so seeds differ only in training)
  workers: 2
  cameras: [front]            # GNFactor/NSactor: the front RGB-D view only
  image_size: 128
  nerf_views: auto            # extra views for the neural feature field (paper: 19); auto: 19 when the model's
                              # rendering loss is on (paper preset), else 0 (the cpu preset: rows 7.6x smaller)
  nerf_image_size: 64         # smaller than the policy images to keep the dataset and rendering cheap on CPU
  augment_every: auto         # PerAct demo augmentation (every n-th dense frame); auto: 10 when
                              # train.use_augmentation_frames, else 0 (not stored)
  perturb:                    # DART: the expert executes noisy versions of its perturbable keyframes, rows keep
    translation_m: 0.0        #   the clean labels; Gaussian std per axis (m), 0 = clean demos
    rotation_deg: 0.0         #   std of the rotation angle (deg)
    probability: 1.0          #   chance that a perturbable keyframe is perturbed
  variations_per_scene: 2     # variation-paired demos: each scene recorded under this many of its task's variations
                              # (its own and the next; at most the task's count), so only the instruction tells the
                              # target; demos_per_task counts demos (50 at 2: 25 scenes x 2); 1 = one per scene (H14-C)
  engine: local               # local | ray (collection workers as Ray actors, at ray.address)

tokenizer:                    # -> nsactor.agents.training.make_tokenizer
  checkpoint: null            # our own tokenizer checkpoint (default: out/tokenizer.pt, pretrained if missing)
  var_checkpoint: null        # VAR's public vae_ch160v4096z32.pth (paper preset only)
  pretrain_steps: 400
  batch_size: 32
  lr: 1.0e-3
  max_maps: 2048

model:                        # -> nsactor.agents.training.model_config
  preset: cpu                 # cpu | paper
  predictor: var              # var (NSactor) | none (ablation)
  overrides:                  # nested NSactorConfig fields, e.g. +model.overrides.fine.half_size=0.2;
    lang_norm: whiten         # the instruction embedding whitened over the training vocabulary, with the paired
                              #   demos (H14-C; model.overrides.lang_norm=none: the raw embedding);
    translation_decode: local_mean  # the Q-weighted mean of the best voxel's 3x3x3 window, not its centre: decoding
                              #   only; 60.5% against argmax's 56.3% on three evaluation seeds (LM-3);
                              # +model.overrides.time_octaves=0: PerAct's raw time input only (the preset's 4-octave
                              #   code is kept, experiments T4);
                              # +model.overrides.voxel_colour=saturation: colours weighted by saturation, so a small
                              #   coloured part tints its voxel (off: helps tap alone, not the ten tasks, experiments
                              #   TPWS80-15 against SAT);
                              # +model.overrides.fine.coarse_entry=pointwise: the fine encoder reads the coarse
                              #   level through a 1x1x1 map, a cheaper step (experiments SPW15)

train:                        # -> the training loop
  steps: 14000                # at most this many steps; the cosine schedule runs over steps or minutes, whichever
                              # runs out first (14,000 beat 10,000 on two seeds, experiments S14-0 / S14-1)
  minutes: 48                 # a wall-clock cap on the training loop (null: none) so the recipe stays within an hour
                              # on a slower host; DAgger rounds and evaluations do not count (experiments M48)
  batch_size: 8               # the global batch: split evenly over the processes of a distributed run
  distributed: false          # true under torchrun: DistributedDataParallel (gloo on CPU, nccl on CUDA)
  device: cpu                 # cpu | cuda (cuda:LOCAL_RANK per process in a distributed run)
  optimizer: lamb             # lamb (PerAct, GNFactor, the paper) | adamw
  lr: 5.0e-3                  # LAMB: a relative step per layer; 2e-2 (the probes' rate) diverged at step ~2000 of 10k
  lr_schedule: cosine         # constant (PerAct) | cosine
  warmup_steps: 100
  weight_decay: 1.0e-6        # PerAct / GNFactor
  task_uniform: true
  se3_augmentation: true
  se3_yaw_deg: 45.0           # augmentation yaw up to +-this (PerAct: 45); 180 probed on the full-circle tasks tap
                              # and slide: no held-out gain (experiments section 14)
  se3_canonical_yaw: true     # true: an augmented label turned past +-90 deg of yaw flips to the
                              # expert's canonical parallel-jaw grasp, for tasks whose labels all are (sampling.py;
                              # H14-C); open: also the open-hand rows of the other tasks (CY-1, not kept)
  use_augmentation_frames: false  # PerAct demo-augmentation rows off: closed loop never sees them (experiments M1)
  checkpoint_every: 500
  log_every: 25
  eval_every: 5000            # intermediate evaluations (Table II best checkpoint); 0 = final only
  eval_episodes: 5            # episodes per task of the intermediate evaluations
  eval_minutes: []            # training-clock minutes of full evaluations (eval.episodes_per_task on every
                              # eval.curve_seeds seed) for success_vs_minutes.png; [] = no curve (bc_multitask_4h)
  dagger:                     # expert-labelled policy rollouts (DAgger) between phases of training
    rounds: 0                 # 0 = off
    episodes_per_task: 0      # policy rollouts per task and round on fresh training scenes (0 = off)
    start: 0.5                # the first round after this fraction of the steps, the others evenly after it
    ratio: 0.5                # fraction of every batch from the DAgger rows once a round has run
    seeds_per_task: 1000      # training scenes reserved for DAgger per task (rounds x episodes must fit)
    tcp_m: 0.04               # on-plan tolerance of the gripper position (nsactor.envs.data.plan)
    tcp_deg: 20.0             # and orientation
    replan: false             # true: off-plan states of tasks whose expert replans from the current state (slide)
                              # are relabelled with its next keyframe; false (and every other task): not stored
    replan_limit: 0           # at most this many relabelled states per episode, the first off the plan (0: no limit)

eval:                         # -> nsactor.envs.data.evaluation.evaluate_policy
  episodes_per_task: 25
  workers: 2
  seed: 1000                  # evaluation scenes are disjoint from the training demos' seeds
  curve_seeds: null           # the evaluation seeds of each train.eval_minutes point and the end (null: [seed])
  generalization: true        # Table III on the four unseen variants
  generalization_episodes: 20
  max_keyframes: 25
  engine: local               # local worker processes | ray (Ray actors at ray.address; same outcomes)
  heldout_demos: 5            # imported RLBench data (data.dir): per-head accuracy on the episodes after the
                              # training split (closed loop runs only for tasks in our suite)

ray:
  address: null               # data.engine / eval.engine = ray: a cluster's head HOST:PORT; null = a local Ray

logger:
  backend: csv                # csv | tensorboard | wandb | '' (none)
  project: nsactor

rerun: "off"                  # off | save (out/rerun/*.rrd per evaluated episode) | spawn | serve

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
