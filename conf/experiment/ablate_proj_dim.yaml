# @package _global_
# Figure 5.2: BTRL projection dimension on natural cheetah_run (2 values × 3 seeds = 6 runs).
#   btrl-train -m experiment=ablate_proj_dim
# A key only BTRL has, so this sweep lives in its own file rather than crossed with `objective`.
defaults:
  - override /objective: btrl
  - override /task: cheetah_run
  - override /background: builtin

trainer:
  steps: 500000

hydra:
  sweeper:
    params:
      objective.proj_dim: 200,1000
      seed: 0,1,2
