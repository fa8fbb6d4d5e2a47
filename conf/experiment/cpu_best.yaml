# @package _global_
# The best CPU preset: Dreamer (pixel reconstruction) with DreamerV3's behaviour learner at experiment=cpu's
# budget (model=small, 50k env steps), with the settings that scored best in the learn check. Measured on clean
# cartpole_swingup (background=none), the sampled evaluation DreamerV3 uses: docs/learning_dreamer_v3.md,
# results/learn_check.json row v3_best_clean.
#   btrl-train experiment=cpu_best background=none task=cartpole_swingup
# It sets the objective because its result was measured with it; objective=<other> is a variant, not the preset.
defaults:
  - cpu
  - override /behavior: dreamer_v3
  - override /objective: dreamer

agent:
  actor_lr: 3.0e-4   # DreamerV3's 3e-5 is for ~25k updates; this budget has 4,500
  critic_lr: 1.0e-3  # the two-hot critic at 8e-5 still valued the plateau at 5-6 of its ~50 by 50k
  noise_color: 1     # pink (1/f) collection noise: 2-3x the upright pole in the replay
behavior:
  gamma: 0.99             # DreamerV3: 0.997
  actor_mean_reg: 1.0e-2  # not DreamerV3: SAC's pull of the pre-tanh mean towards 0, against a mean at the bound
  eval_policy: sample     # DreamerV3 evaluates a policy sample
  replay_value: 0.3       # DreamerV3's repval loss: the critic also learns from the replayed real rewards
model:
  kl_balance: dreamerv3  # = dreamerv3_head, danijar/dreamerv3's KL split today (dynamics 1.0, representation 0.1) ...
  free_nats: 1.0         # ... with its free bits, 1 nat per step
  free_nats_mode: step
trainer:
  train_ratio: 0.1      # twice experiment=cpu's updates, each on half the batch: the same frames per env step,
  batch_size: 8         # about 1.3x the time
callbacks:
  evaluate:
    extra_policies: [mean]  # the actor's mean too, as eval/return_mean_policy
