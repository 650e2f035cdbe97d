# A tuning sweep for --search optuna: learning rate, discount and updates per step of the
# `quick` preset, 8 Optuna suggestions x 2 seeds, ASHA on the validation score.
#   uv run python experiments/sweep.py experiments/spaces/tune-lr.yaml --search optuna
description: lr x gamma x updates per step on the quick preset (Optuna TPE)
preset: quick
set:
  epochs: 10
  log_tracks: false
seeds: [0, 1]
samples: 8
params:
  lr: {loguniform: [1.0e-5, 3.0e-4]}
  gamma: {uniform: [0.95, 0.995]}
  updates_per_step: {choice: [8, 16, 32]}
metric: val/score
mode: max
scheduler: {asha: {grace_period: 3, reduction_factor: 2}}
test: {set: test_10k, count: 1000}
