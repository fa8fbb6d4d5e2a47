# Temporal Predictive Coding (Nguyen et al. 2021; VinAIResearch/TPC-tensorflow): NCE between the prior of
# step t and a noisy code of o_t, negatives = the other sequences at step t, first 5 steps skipped.
# TPC's loss has no KL term: add model.kl_scale=0 for that (btrl keeps Dreamer's KL by default).
_target_: btrl.objectives.TPCObjective
_partial_: true
weight: 1.0
noise: 0.2            # std of the Gaussian noise on the code
warm_up: 5            # first steps of each window left out of nce and consistency
consistency: 0.1      # log N(code; prior) (TPC anneals 0.05 -> 0.1 over pretraining; here fixed)
iid_weight: 1.0       # TPC's state-observation NCE (codes vs noisy codes)
center_weight: 0.01   # -|mean code|²
code: posterior       # the posterior mean; `embed`: TPC's own head on the embedding
stoch: ${model.stoch}
code_units: ${model.hidden}
