# python recipes/render_tasks.py out=DIR
tasks: all
out: task_images
seed: 0
camera: front
image_size: 256      # larger than the policy's 128 so a person can see details
variations: first    # first | all (one picture per variation)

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
