# python recipes/bc_multitask.py --config-name bc_multitask_4h               (4 training hours on the 2 cores)
# python recipes/bc_multitask.py --config-name bc_multitask_4h resume=true   (continue it after a kill)
# The default over four hours: the same 50 demos per task, half the rate, the training clock at 4 hours, full
# evaluations at 1, 2 and 4 training hours on two evaluation seeds, success_vs_minutes.png and its table in results.md.
defaults:
  - bc_multitask
  - _self_

out: runs/bc_multitask_4h

train:
  steps: 100000               # more than 4 hours hold at ~210 ms per step: the clock ends the run and the schedule
  minutes: 240                # the training clock (evaluations and DAgger rounds do not count)
  lr: 2.5e-3                  # half the hour's 5e-3: over a 4-hour cosine that rate stayed high, the loss stalled at
                              # ~7 and the rotation and gripper losses diverged at 14-19k steps (experiments 4H-1)
  eval_every: 0               # the curve's evaluations replace the 5-episode ones
  eval_minutes: [60, 120]     # the 240-minute point is the final evaluation

eval:
  curve_seeds: [1000, 2000]   # 25 episodes per task on each: two seeds halve the evaluation's own noise
