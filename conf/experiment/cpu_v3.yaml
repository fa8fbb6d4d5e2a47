# @package _global_
# experiment=cpu with DreamerV3's behaviour learner (behavior=dreamer_v3) and the settings that scored best with it
# at this budget (README, "A faster actor, and more actor-critic updates per batch"; clean cartpole, Dreamer
# objective, 4 seeds: finals 167.4, 229.0, 105.2, 96.0 sampled, 3.2x random on average, 2 of 4 seeds >= 3x).
# experiment=cpu's 2,250 updates are a tenth of DreamerV3's at 50k env steps, so the actor and critic learn
# faster, the discount looks 100 steps ahead instead of 333, and the actor's pre-tanh mean is kept off the
# bound. Evaluated as DreamerV3 does (a policy sample), the actor's mean logged beside it.
#   btrl-train experiment=cpu_v3 background=none task=cartpole_swingup
defaults:
  - cpu
  - override /behavior: dreamer_v3

agent:
  actor_lr: 3.0e-4   # DreamerV3's 3e-5 is for ~25k updates; Dreamer v1's 8e-5 left the actor 1 of 3 seeds here
  critic_lr: 1.0e-3  # the two-hot critic at 8e-5 still valued the plateau at 5-6 of its ~50 by 50k
behavior:
  gamma: 0.99            # DreamerV3: 0.997
  actor_mean_reg: 1.0e-2  # not DreamerV3: SAC's pull of the pre-tanh mean towards 0 (README)
  eval_policy: sample
callbacks:
  evaluate:
    extra_policies: [mean]
