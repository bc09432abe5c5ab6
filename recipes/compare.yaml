# python recipes/compare.py seeds=[0,1,2] out=runs/compare budget=both ["overrides=['train.steps=500']"]
methods: [var, none]      # model.predictor of each row: NSactor and the GNFactor-like ablation
seeds: [0]
out: runs/compare
overrides: []             # extra bc_multitask overrides applied to every run, e.g. ['train.steps=500']
eval_seeds: [1000, 2000]  # every run's final checkpoint on these evaluation seeds (25 episodes per task each; the
                          # first is bc_multitask's eval.seed); two halve the evaluation's own noise
budget: steps             # steps: equal steps | time: equal wall time (the others get steps x time_ratio) | both
time_ratio: null          # NSactor's step time / the ablation's; null: measured once in alternating rounds
                          # (agents.benchmarks.step_time_ratio) and kept in compare.json for resumed calls;
                          # runs: the finished equal-steps runs' own timings.step_ms (mean over seeds; they are
                          # trained first), for runs made under the same conditions, e.g. side by side
run_missing: true         # false: train nothing, report the runs finished so far (paired seeds only)
fit_last: 0.1             # the training fit table: mean of each head's logged accuracy over this last fraction of steps
n_boot: 10000             # paired-bootstrap resamples over episodes for the difference's interval
level: 0.95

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
