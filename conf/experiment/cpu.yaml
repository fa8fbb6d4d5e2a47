# @package _global_
# A small model sized for two CPU cores: 50k env steps in ~25 min on one core (`make learn-check`: cartpole_swingup;
# its goal of 3x random is not reached yet, see the README).
defaults:
  - override /model: small

behavior:
  actor_units: 128
  actor_layers: 3
  critic_units: 128
  critic_layers: 2
trainer:
  steps: 50000
  prefill: 5000
  train_every: 1000
  train_ratio: 0.05      # 50 updates per 1000 env steps
  # 64 short windows, not 16 long ones: as many frames and a little faster, but 4x the independent states
  # per batch. The reward head learns sooner (benchmarks/reward_probe.py) and BTRL left the 74 plateau in
  # 2 of 2 seeds, which no 16 x 32 run on natural backgrounds did (README, learn check).
  batch_size: 64
  batch_length: 8
  log_every: 50
  precision: bf16        # autocast: 1.4-1.5x faster small-size updates on this CPU (AMX); see the README
callbacks:
  evaluate:
    every: 5000
    episodes: 2
  checkpoint:
    every: 10000
  log_video:
    every: 50000
replay:
  capacity_frames: 200000
