# DreamerV3's actor-critic learned in imagination (Hafner et al. 2023; what is in and out: README and
# src/btrl/behavior/dreamer_v3.py). Same sizes as dreamer_v1, so experiment files resize both alike.
_target_: btrl.behavior.DreamerV3Behavior
_partial_: true  # feat_dim and action_dim come from the world model at run time
horizon: 15
gamma: 0.997          # 1 - 1/333, DreamerV3's horizon of 333 steps
lambda_: 0.95
actor_units: 400
actor_layers: 4
critic_units: 400
critic_layers: 3
# Actor: Normal(tanh(mean), std), std in [min_std, max_std]; noise is added after the squashing.
min_std: 0.1
max_std: 1.0
actor_entropy: 3.0e-4  # a fixed weight: returns are normalised, so it means the same on every task
actor_grad: reinforce  # reinforce (DreamerV3 today) | backprop (the 2023 paper, for continuous actions)
actor_mean_reg: 0.0    # > 0: pull the pre-tanh mean towards 0 (SAC's regulariser; not DreamerV3), against saturation
# Critic: two-hot over `bins` bins (laid out by critic_twohot), regularised towards its slow EMA copy.
bins: 255
critic_twohot: symlog  # symlog: 2023's bins (predicts symexp of E[symlog G]) | symexp: HEAD's (predicts E[G])
slow_critic_rate: 0.02
slow_critic_reg: 1.0
slow_target: false     # true: the λ-return bootstraps from the slow critic (DreamerV2's target network)
# Return normalisation: EMA of the return_low..return_high percentile range, at least return_floor.
return_decay: 0.99
return_low: 5.0
return_high: 95.0
return_floor: 1.0
# > 0: the critic also learns at the replayed states from the real rewards (DreamerV3 HEAD's repval loss, 0.3)
replay_value: 0.0
# Evaluation: the actor's mean (Dreamer v1's protocol; the learn check's tables) or `sample` (DreamerV3 samples).
eval_policy: mean
