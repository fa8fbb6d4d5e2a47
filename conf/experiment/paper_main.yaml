# @package _global_
# Figure 5.1 of the report: Dreamer vs CVRL vs BTRL on the six natural-background tasks, 3 seeds, 500k env steps.
#   btrl-train -m experiment=paper_main                         (162 runs; add hydra/launcher=joblib|btrl_slurm)
#   btrl-train -m experiment=paper_main seed=0 trainer.steps=50000 model=small   (a quick look)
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
