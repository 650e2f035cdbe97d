# The sensitivity study of docs/results/sensitivity.md: one factor at a time around a short
# version of the `quick` preset (paper-km reward), 2 training seeds per point, ASHA on.
#   uv run python experiments/sweep.py experiments/spaces/sensitivity.yaml --cpus 2
# Budget: (1 base + 15 moved values) x 2 seeds = 32 trials of at most 3 epochs (150 training
# scenarios each). Each point moves one value away from the base; the others stay at the base.
description: one-at-a-time sensitivity of the reward weights, learning settings, observation bounds and action resolution
preset: quick
set:
  epochs: 3
  log_tracks: false
seeds: [0, 1]
design: one_at_a_time
params:
  # reward (memorandum Eq. 6, 7, Table 3): w1 step energy, w2 progress, w3 late, w4 extra energy
  sim.reward.w_energy: {grid: [-0.002, -0.02]}
  sim.reward.w_progress: {grid: [0.001, 0.0, 0.01]}
  sim.reward.w_late: {grid: [-0.5, 0.0]}
  sim.reward.w_extra_energy: {grid: [-0.001, -0.01]}
  sim.reward.terminal_base: {grid: [0.75, 0.0]}
  sim.reward.w_nmac: {grid: [-1.0, 0.0, -10.0]}
  sim.reward: {grid: [paper-km, energy]}          # the whole reward by name
  # learning
  gamma: {grid: [0.99, 0.95]}
  lr: {grid: [3.0e-5, 1.0e-4]}
  updates_per_step: {grid: [32, 8]}
  eps_end: {grid: [0.25, 0.05]}
  # observation bounds: rel_x/rel_y at the 6000 m broadcast range instead of 4200 m
  sim.obs_bounds: {grid: [{}, {rel_x: [-6000, 6000], rel_y: [-6000, 6000]}]}
  # action resolution: heading offsets every 1 deg (91 actions) or every 5 deg (19 actions)
  sim.offset_step_deg: {grid: [1, 5]}
metric: val/score
mode: max
scheduler: {asha: {grace_period: 2, reduction_factor: 2}}
test: {set: test_10k, count: 1000}
