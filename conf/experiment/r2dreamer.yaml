# @package _global_
# R2-Dreamer's set-up (Barlow Twins in DreamerV3, ICLR 2026; NM512/r2dreamer): experiment=dreamer_v3 with the
# Barlow Twins objective in R2's form (objective=btrl_r2: a bias-free linear projection of the features, the
# embedding detached, weight 0.05, λ 5e-4) and no decoder. R2-Dreamer ran on clean DMC; here it also runs on
# natural backgrounds:
#   btrl-train experiment=r2dreamer task=cheetah_run background=builtin
defaults:
  - dreamer_v3
  - override /objective: btrl_r2
