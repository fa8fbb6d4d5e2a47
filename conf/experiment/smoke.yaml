# @package _global_
# Seconds on a CPU, tiny sizes — used by the tests. Still at least one update, evaluation, log and checkpoint.
defaults:
  - override /model: tiny

env:
  size: 64
  episode_length: 100   # 50 agent steps
  cache_mb: 64
behavior:
  horizon: 5
  actor_units: 32
  actor_layers: 2
  critic_units: 32
  critic_layers: 2
trainer:
  steps: 400
  prefill: 100
  train_every: 100
  train_ratio: 0.02     # 2 updates per burst
  batch_size: 4
  batch_length: 8
  log_every: 2
callbacks:
  evaluate:
    every: 200
    episodes: 1
  checkpoint:
    every: 200
  log_video:
    every: 400
    fps: 10
  probe: null           # its own test turns it on
replay:
  capacity_frames: 10000
