# @package _global_
# Figure 5.3: weight of the Barlow Twins term in the world-model loss on natural cheetah_run
# (the report's optimum: 0.001; above 1 training collapses). 6 values × 3 seeds = 18 runs.
#   btrl-train -m experiment=ablate_bt_weight
defaults:
  - override /objective: btrl
  - override /task: cheetah_run
  - override /background: builtin

trainer:
  steps: 500000

hydra:
  sweeper:
    params:
      objective.weight: 1e-4,1e-3,1e-2,1e-1,1,10
      seed: 0,1,2
