# CVRL: InfoNCE between latent feature and observation embedding, negatives = all B·T pairs.
_target_: btrl.objectives.InfoNCEObjective
_partial_: true
weight: 1.0
dim: 200
feat_units: 200
embed_units: 400
head_activation: true  # CVRL's heads end with an ELU (obs_enc2, state_merge2); false: a linear last layer
target: posterior      # or prior: score o_t's embedding against p(s_t | s_t-1, a_t-1)
