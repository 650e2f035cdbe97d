# The second part of the sensitivity study (docs/results/sensitivity.md): the factors the
# first sweep (sensitivity.yaml) had not reached when its time ran out, same base, seed 0.
#   uv run python experiments/sweep.py experiments/spaces/sensitivity-b.yaml --cpus 2
# The base point is rerun too (same config and seed as p000-s0 of the first sweep).
description: one-at-a-time sensitivity, second part (w4, no NMAC penalty, action resolution)
preset: quick
set:
  epochs: 3
  log_tracks: false
seeds: [0]
design: one_at_a_time
params:
  sim.reward.w_extra_energy: {grid: [-0.001, -0.01]}
  sim.reward.w_nmac: {grid: [-1.0, 0.0]}
  sim.offset_step_deg: {grid: [1, 5]}
metric: val/score
mode: max
scheduler: {asha: {grace_period: 2, reduction_factor: 2}}
test: {set: test_10k, count: 1000}
