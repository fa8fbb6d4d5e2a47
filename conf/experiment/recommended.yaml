# @package _global_
# paper_main's grid (six natural-background tasks, 3 seeds, 500k env steps) with the objective the
# representation benchmark recommends (README, measuring representations): R2-Dreamer's form of Barlow Twins.
#   btrl-train -m experiment=recommended hydra/launcher=btrl_slurm      (6 × 3 = 18 runs)
# On natural backgrounds the reward scaled x100 was what moved btrl_r2 off cartpole's plateau at experiment=cpu
# (README, "Natural cartpole"; measured on cartpole only, so not the default here):
#   btrl-train -m experiment=recommended model.reward_scale=100
defaults:
  - override /background: builtin
  - override /objective: btrl_r2

trainer:
  steps: 500000

hydra:
  sweeper:
    params:
      task: cartpole_swingup,cheetah_run,walker_run,pendulum_swingup,hopper_hop,cup_catch
      seed: 0,1,2
