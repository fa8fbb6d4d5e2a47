# Everything outside the core loop. Set one to null to drop it (`callbacks.log_video=null`).
evaluate:
  _target_: btrl.callbacks.Evaluate
  every: 10000         # env steps
  episodes: 5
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
