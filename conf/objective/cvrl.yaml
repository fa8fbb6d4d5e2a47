# CVRL: InfoNCE between latent feature and observation embedding, negatives = all B·T pairs.
_target_: btrl.objectives.InfoNCEObjective
_partial_: true
weight: 1.0
dim: 200
feat_units: 200
embed_units: 400
