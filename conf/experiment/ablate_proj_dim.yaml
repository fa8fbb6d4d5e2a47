# @package _global_
# Figure 5.2: BTRL projection dimension on natural cheetah_run. BTRL-only keys live in their own file.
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
