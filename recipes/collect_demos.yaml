# python recipes/collect_demos.py tasks=all demos_per_task=10 workers=2 seed=0 out=DIR
# python recipes/collect_demos.py ... engine=ray ray.address=HEAD_IP:6379 workers=32   (a Ray cluster; README)
tasks: train            # 'all', 'train' (the ten training tasks), 'eval_only', a name or a list [a,b]
demos_per_task: 10
workers: 2
seed: 0
out: data/demos
cameras: [front]        # policy cameras stored for voxelization (GNFactor/NSactor: front only)
image_size: 128
nerf_views: 19          # extra neural-field views per keyframe (paper: 19)
nerf_image_size: 128
augment_every: 0        # PerAct demo augmentation: every n-th dense frame (PerAct: 10); 0 = off
max_keyframes: 25
perturb:                # DART: noisy versions of the expert's perturbable keyframes (approach, retreat, transport);
  translation_m: 0.0    #   rows keep the plan's clean keyframe as label; a demo is kept only if it still succeeds.
  rotation_deg: 0.0     #   Gaussian std per axis (m) and of the rotation angle (deg); 0 = clean demos
  probability: 1.0      #   chance that a perturbable keyframe is perturbed
variations_per_scene: 1 # variation-paired demos: each scene under this many of its task's variations (its own and
                        # the next, at most the task's count); demos_per_task counts demos; 1 = one demo per scene
progress: true
engine: local           # local (worker processes on this machine) | ray (Ray actors, one per worker)
ray:
  address: null         # engine=ray: a running cluster's head HOST:PORT; null starts a local Ray instance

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
