# python recipes/check_experts.py tasks=all episodes=50 seed=0 out=experts.json
tasks: all            # 'all', 'train', 'eval_only', one name, or a list: tasks=[phone_on_base,slide_block_to_color_target]
episodes: 50          # fresh scenes per task
seed: 0               # episode i of task t always gets the same scene for a given seed
out: null             # JSON report path (optional)
progress: true
env:
  max_keyframes: 25
  magic_grasp: false  # RLBench-style attach (documented option; real friction grasps by default)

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
