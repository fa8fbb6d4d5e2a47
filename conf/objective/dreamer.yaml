# Dreamer: reconstruct pixels from the latent feature; the decoder mirrors the encoder's depth.
_target_: btrl.objectives.ReconstructionObjective
_partial_: true
weight: 1.0
depth: ${model.cnn_depth}
