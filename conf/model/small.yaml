# CPU-friendly: about a quarter of Dreamer v1's update cost, still enough for cartpole on two cores.
defaults:
  - dreamer_v1
  - _self_
cnn_depth: 16
deter: 128
stoch: 30
hidden: 128
reward_units: 200
