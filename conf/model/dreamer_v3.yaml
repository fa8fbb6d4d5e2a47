# DreamerV3's world model (Hafner et al. 2023) at the paper's small size (S: deter 512, hidden 512, CNN depth 32):
# 32 categorical latents of 32 classes, LayerNorm GRU, SiLU + LayerNorm, symlog two-hot reward head.
# For GPUs; experiment=cpu* pick model=dreamer_v3_cpu. obs_shape, action_dim and objective come at run time.
_target_: btrl.world_model.DreamerV3WorldModel
_partial_: true
cnn_depth: 32
deter: 512
stoch: 32              # categorical latents ...
classes: 32            # ... of this many classes each: a 1024-wide one-hot sample
hidden: 512
unimix: 0.01           # 1% uniform mixed into every latent's probabilities
learned_init: true     # deter_0 = tanh(W), learned; false: zeros
reward_units: 512
reward_layers: 2        # every MLP of the S size has 2 layers of 512
reward_bins: 255       # two-hot over symlog(reward) in [-20, 20]
free_nats: 1.0         # per time step ...
free_nats_mode: step
kl_scale: 1.0
kl_balance: dreamerv3_2023  # dyn 0.5 / rep 0.1 (the 2023 paper); dreamerv3_head: 1.0 / 0.1 (danijar/dreamerv3 today)
reward_scale: 1.0
