# Smoke tests only (an update takes milliseconds); learns nothing useful.
defaults:
  - dreamer_v3
  - _self_
cnn_depth: 4
deter: 16
stoch: 4
classes: 4
hidden: 16
reward_units: 16
reward_layers: 1
reward_bins: 15
