# Everything outside the core loop. Set one to null to drop it (`callbacks.log_video=null`).
evaluate:
  _target_: btrl.callbacks.Evaluate
  every: 10000         # env steps
  episodes: 5
  extra_policies: []   # dreamer_v3: also play [mean] or [sample] and log eval/return_<policy>_policy beside eval/return
checkpoint:
  _target_: btrl.callbacks.Checkpoint
  every: 10000         # env steps
log_video:
  _target_: btrl.callbacks.LogVideo
  every: 50000         # env steps; eval episode and (Dreamer) open-loop prediction
  fps: 20
  length: 50           # frames per open-loop video: 5 context, then imagined
progress:
  _target_: btrl.callbacks.ProgressBar
collapse_watch:
  _target_: btrl.callbacks.CollapseWatch
  max_rank: 1.1        # warn once when diagnostics/{feat,embed}/effective_rank falls to this (1 = constant)
probe:
  _target_: btrl.probe.Probe
  every: 10000         # env steps; linear probes of the latent state (README: measuring representations)
  episodes: 2          # test episodes on the eval videos (actor's mode)
  train_episodes: 8    # the replay's newest episodes fit the probes
  horizons: [1, 15]    # open-loop prior steps probed besides the posterior
