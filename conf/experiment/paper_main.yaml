# @package _global_
# Figure 5.1 of the report: Dreamer vs CVRL vs BTRL on the six natural-background tasks, 3 seeds, 500k env steps.
#   btrl-train -m experiment=paper_main hydra/launcher=btrl_slurm      (3 × 6 × 3 = 54 runs)
# A sweep key given on the command line replaces this file's values for it, so it shrinks the sweep:
#   btrl-train -m 'experiment=[paper_main,smoke]' seed=0 task=cartpole_swingup    (3 runs at smoke scale)
defaults:
  - override /background: builtin

trainer:
  steps: 500000

hydra:
  sweeper:
    params:
      objective: dreamer,cvrl,btrl
      task: cartpole_swingup,cheetah_run,walker_run,pendulum_swingup,hopper_hop,cup_catch
      seed: 0,1,2
