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
form: report              # two MLP projectors; `r2` is R2-Dreamer's (see objective=btrl_r2)
target: posterior         # or prior: contrast o_t's embedding with p(s_t | s_t-1, a_t-1) (report §6.1.3)
eps: 1.0e-5
variance_floor: absolute  # batch norm's sqrt(var + eps); relative scales eps by the input's variance
