# python recipes/gpu_check.py out=gpu_check.json       (a CUDA machine; about 5-10 minutes)
device: auto            # auto (cuda if available) | cuda | cpu
presets: [paper, cpu]   # the paper-size model and the cpu coarse-to-fine cascade
batch_size:             # GPU batch sizes (halved once per out-of-memory)
  paper: 8
  cpu: 64
steps: 200              # timed training steps per preset
warmup: 10              # untimed steps first (cuDNN autotuning, allocator warm-up)
max_seconds: 240        # per preset: stop timing early after this long
lr: 5.0e-3
bf16: false             # bfloat16 autocast (the paper's numbers are fp32)
nerf_image_size: 64     # the extra views' size when the rendering loss is on (paper preset)
seed: 0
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
