# Dreamer v1 sizes (Hafner et al. 2020). obs_shape, action_dim and objective are passed at run time.
_target_: btrl.world_model.WorldModel
_partial_: true
cnn_depth: 32
deter: 200
stoch: 30
hidden: 200
reward_units: 400
reward_layers: 2
min_std: 0.1
free_nats: 3.0
kl_scale: 1.0
reward_scale: 1.0      # DreamerPro scales the reward loss x1000 on natural backgrounds
kl_balance: null       # null: one KL (Dreamer v1); α: DreamerV2's (0.8); dreamerv3_2023: dyn 0.5 / rep 0.1;
                       # dreamerv3_head (or its older name dreamerv3): dyn 1.0 / rep 0.1
free_nats_mode: batch  # batch: clamp the batch-mean KL (v1); step: per time step (DreamerV3); dim: free bits per dim
