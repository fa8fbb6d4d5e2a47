# TensorBoard (<run>/tb) and metrics.jsonl, which every run writes; nothing else.
wandb: null
