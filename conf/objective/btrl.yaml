# BTRL: Barlow Twins between projections of embedding and latent feature (the report's optima, ch. 5.3).
_target_: btrl.objectives.BarlowTwinsObjective
_partial_: true
weight: 0.001
lambd: 0.01
proj_dim: 1000
proj_units: 400
proj_layers: 1
detach_embed: false
normalize: false
