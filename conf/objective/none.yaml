# No representation objective: the latent is trained by reward + KL only. The control every
# decoder-free objective must beat.
_target_: btrl.objectives.NoObjective
_partial_: true
weight: 0.0
