# DreamerV3's world model at a CPU size, the counterpart of model=small: CNN depth 16, deter/hidden 128, 16 × 16
# categorical latents. What experiment=cpu_dreamer_v3 trains.
defaults:
  - dreamer_v3
  - _self_
cnn_depth: 16
deter: 128
stoch: 16
classes: 16
hidden: 128
reward_units: 128
