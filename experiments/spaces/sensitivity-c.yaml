# The third part of the sensitivity study (docs/results/sensitivity.md): n-step returns, the
# dueling head and w1 (step energy, which the first sweep did not reach), same base, 2 seeds.
#   nice -n 19 uv run python experiments/sweep.py experiments/spaces/sensitivity-c.yaml --cpus 2
# Budget: (1 base + 4 moved values) x 2 seeds = 10 trials of at most 3 epochs.
description: one-at-a-time sensitivity, third part (n-step returns, dueling head, w1)
preset: quick
set:
  epochs: 3
  log_tracks: false
seeds: [0, 1]
design: one_at_a_time
params:
  n_step: {grid: [1, 3, 5]}
  dueling: {grid: [false, true]}
  sim.reward.w_energy: {grid: [-0.002, -0.02]}
metric: val/score
mode: max
scheduler: {asha: {grace_period: 2, reduction_factor: 2}}
test: {set: test_10k, count: 1000}
