# The SLURM code path run on this machine (submitit's local executor): what the tests use.
defaults:
  - submitit_local

timeout_min: 60
gpus_per_node: 0
cpus_per_task: 1
