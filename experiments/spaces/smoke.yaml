# Smallest sweep that exercises everything: 2 trials of the `tiny` preset on local Ray
# (seconds each), ASHA on, held-out test on 20 scenarios. The CI test runs it.
description: smoke test of the sweep machinery (tiny preset, 2 trials)
preset: tiny
set:
  epochs: 2
  log_tracks: false
seeds: [0]
params:
  lr: {grid: [1.0e-3, 3.0e-3]}
metric: val/deconflicted_pct
mode: max
scheduler: {asha: {grace_period: 1, reduction_factor: 2}}
test: {set: test_10k, count: 20}
