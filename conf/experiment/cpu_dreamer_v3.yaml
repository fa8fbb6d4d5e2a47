# @package _global_
# experiment=cpu_best with DreamerV3's world model at a CPU size (model=dreamer_v3_cpu: 16 × 16 categorical
# latents, LayerNorm GRU, symlog two-hot reward head) in place of Dreamer v1's: the same budget, behaviour and
# optimiser settings, so a difference in returns is the world model's (its own KL weights included).
#   btrl-train experiment=cpu_dreamer_v3 background=none task=cartpole_swingup
defaults:
  - cpu_best
  - override /model: dreamer_v3_cpu

model:
  kl_balance: dreamerv3_2023  # the v3 model's own KL (cpu_best sets dreamerv3_head's 1.0 / 0.1 for Dreamer v1's)
  free_nats: 1.0
  free_nats_mode: step
