# @package _global_
# A small model sized for two CPU cores: its 50k env steps take about 30-45 min on one CPU core with AMX (the
# learn check measured 28 and 36 min on cartpole_swingup, bf16), longer on a CPU without bf16 hardware, which
# runs float32 (trainer.precision=auto; README, "Precision on a CPU without bf16 hardware").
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
  # 64 x 8 windows (same frames, 4x the independent states) let BTRL leave the 74 plateau for a while but
  # kept Dreamer on it even on clean DMC, where 16 x 32 reaches 4.3x random (README, learn check).
  batch_size: 16
  batch_length: 32
  log_every: 50
  precision: auto        # bf16 autocast where the CPU has AMX or AVX512-BF16 (1.4-1.5x faster), else float32 (README)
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
