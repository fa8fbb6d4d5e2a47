# @package _global_
# Figure 5.3: weight of the Barlow Twins term in the world-model loss (the report's optimum: 0.001).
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
