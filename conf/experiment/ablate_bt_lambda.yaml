# @package _global_
# Figure 5.4: λ, the weight of the off-diagonal Barlow Twins term, on natural cheetah_run
# (the report's optimum: 0.01). 4 values × 3 seeds = 12 runs.
#   btrl-train -m experiment=ablate_bt_lambda
defaults:
  - override /objective: btrl
  - override /task: cheetah_run
  - override /background: builtin

trainer:
  steps: 500000

hydra:
  sweeper:
    params:
      objective.lambd: 1e-3,1e-2,1e-1,1
      seed: 0,1,2
