# Dreamer v1 actor-critic learned in imagination.
_target_: btrl.behavior.ActorCritic
_partial_: true  # feat_dim and action_dim come from the world model at run time
horizon: 15
gamma: 0.99
lambda_: 0.95
actor_units: 400
actor_layers: 4
critic_units: 400
critic_layers: 3
init_std: 5.0
min_std: 1.0e-4
mean_scale: 5.0
# Entropy bonus on the actor (0 = Dreamer v1). A knob against the tanh policy saturating into a constant
# action (see ActorCritic.sample_entropy); 1e-3 and 1e-2 did not lift experiment=cpu off that plateau.
actor_entropy: 0.0
# Keras's Glorot-uniform weights and zero biases on every layer, as Dreamer v1 (a correction; `torch` keeps
# PyTorch's default initialisation, what btrl used before).
init: keras
