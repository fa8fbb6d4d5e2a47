# R2-Dreamer's form of the Barlow Twins objective (NM512/r2dreamer): one bias-free linear projector from the
# feature to the embedding size, the embedding side raw and detached, standardised with the unbiased
# std + 1e-8, C = x1ᵀx2 / (B·T), weight 0.05, λ 5e-4.
defaults:
  - btrl
  - _self_
weight: 0.05
lambd: 5.0e-4
form: r2
detach_embed: true
eps: 1.0e-8
variance_floor: relative  # eps as a fraction of the input's std, so it never dominates a small-scale input
