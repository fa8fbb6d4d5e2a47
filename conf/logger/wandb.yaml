# TensorBoard and metrics.jsonl, plus Weights & Biases: the same scalars, images and videos (pip install 'btrl[wandb]').
# Without a network: WANDB_MODE=offline (or logger.wandb.mode=offline); `wandb sync <run>/wandb/offline-run-*` uploads.
wandb:
  _target_: btrl.loggers.WandbLogger
  _partial_: true      # the run directory and the run's config come at run time
  project: btrl
  entity: null         # your W&B team or user; null: your default
  group: null          # e.g. the sweep's name
  tags: []
  mode: null           # online | offline | disabled; null: WANDB_MODE, else online
