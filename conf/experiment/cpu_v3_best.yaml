# @package _global_
# experiment=cpu_v3 + the four changes that, together, met the learn check's goal with behavior=dreamer_v3 (clean
# cartpole, Dreamer objective, seeds 0-2: finals 216.4, 156.0, 176.2 sampled, every seed >= 3x random; README, "A
# faster actor"). Three are DreamerV3's; the fourth spends more compute on the same replayed frames:
#   btrl-train experiment=cpu_v3_best background=none task=cartpole_swingup
defaults:
  - cpu_v3

behavior:
  replay_value: 0.3     # DreamerV3's repval loss: the critic also learns from the replayed real rewards
model:
  kl_balance: dreamerv3  # DreamerV3's KL split (dynamics 1.0, representation 0.1) ...
  free_nats: 1.0         # ... with its free bits, 1 nat per step
  free_nats_mode: step
agent:
  noise_color: 1        # pink (1/f) collection noise: 2-3x the upright pole in the replay
trainer:
  train_ratio: 0.1      # twice experiment=cpu's updates, each on half the batch: the same frames per env step,
  batch_size: 8         # about 1.3x the time
