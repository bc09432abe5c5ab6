# python recipes/evaluate.py checkpoint=PATH tasks=all episodes_per_task=25 workers=2 seed=0 out=DIR
checkpoint: ???       # a training checkpoint (checkpoints/final.pt), or 'expert' for the scripted expert
tasks: train          # 'all', 'train', 'eval_only', a name or a list
episodes_per_task: 25
workers: 2
seed: 0               # episode i of task t always gets the scene of episode_seeds(seed, t, n)[i]
out: eval_out
max_keyframes: 25
episode_timeout: 600  # s; a worker stuck longer on one episode is restarted and the episode counted as failed
cameras: [front]
image_size: 128
oracle: []            # diagnostic: action fields taken from the expert, e.g. [quaternion,gripper_open]
translation_decode: null  # null: the checkpoint's; argmax (best voxel's centre) | local_mean (Q-weighted 3x3x3 mean)
rerun: "off"          # off | save | spawn | serve
progress: true
engine: local         # local worker processes | ray (Ray actors; same per-episode outcomes)
ray:
  address: null       # engine=ray: a running cluster's head HOST:PORT; null starts a local Ray instance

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
