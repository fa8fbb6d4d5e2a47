# @package _global_
# DreamerV3 (Hafner et al. 2023) at its small size, on a GPU: its world model (model=dreamer_v3), its behaviour
# (behavior=dreamer_v3), its optimiser settings and batch, with Dreamer's pixel reconstruction.
#   btrl-train experiment=dreamer_v3 task=cartpole_swingup       (natural backgrounds, the default; clean: background=none)
# What differs from the 2023 paper's code: no continuation head (DMC has no terminals). (Adam is the paper's; the
# LaProp and adaptive clipping of later DreamerV3 versions are not here.)
defaults:
  - override /model: dreamer_v3
  - override /behavior: dreamer_v3
  - override /objective: dreamer

agent:
  model_lr: 1.0e-4
  actor_lr: 3.0e-5
  critic_lr: 3.0e-5
  model_eps: 1.0e-8
  actor_eps: 1.0e-5
  critic_eps: 1.0e-5
  model_clip: 1000.0
  actor_clip: 100.0
  critic_clip: 100.0
  expl_noise: 0.0     # DreamerV3 collects plain policy samples, no extra Gaussian noise
behavior:
  actor_units: 512    # the S size: every MLP 2 × 512
  actor_layers: 2
  critic_units: 512
  critic_layers: 2
  eval_policy: sample # DreamerV3 evaluates a policy sample
  actor_grad: backprop  # the 2023 paper's for continuous actions (actor_grad_cont); btrl's default is HEAD's reinforce
trainer:
  steps: 500000
  batch_size: 16
  batch_length: 64
  # DreamerV3's train ratio 512 (replayed steps per policy step) at action repeat 2: 256 replayed frames per env
  # frame, i.e. one 16 × 64 update per 4 env frames, interleaved with collection as DreamerV3 does.
  train_ratio: 0.25
  train_every: 4
