# @package _global_
# R2-Dreamer's set-up (Barlow Twins in DreamerV3, ICLR 2026; NM512/r2dreamer), as far as btrl's keys reach:
# experiment=dreamer_v3 with the Barlow Twins objective in R2's form (objective=btrl_r2: a bias-free linear
# projection of the features to the embedding's size, the embedding detached, weight 0.05, λ 5e-4) and no decoder,
# and R2-Dreamer's other settings that btrl has: KL dyn 1.0 / rep 0.1, the replay-value loss (0.3), the critic's
# symexp two-hot bins, 1M env steps. Not here: its LaProp optimiser with adaptive clipping and warm-up, its
# block GRU size (deter 2048, 16 classes), the actor's output scale. R2-Dreamer ran on clean DMC; here it also runs
# on natural backgrounds:
#   btrl-train experiment=r2dreamer task=cheetah_run background=builtin
defaults:
  - dreamer_v3
  - override /objective: btrl_r2

model:
  kl_balance: dreamerv3_head
behavior:
  replay_value: 0.3
  critic_twohot: symexp
trainer:
  steps: 1000000
