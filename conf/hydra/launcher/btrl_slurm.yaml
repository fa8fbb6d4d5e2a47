# SLURM through hydra-submitit-launcher (pip install 'btrl[cluster]'); one GPU per run.
#   btrl-train -m experiment=paper_main hydra/launcher=btrl_slurm hydra.launcher.partition=gpu
defaults:
  - submitit_slurm

partition: null          # your cluster's GPU partition
gpus_per_node: 1
tasks_per_node: 1
cpus_per_task: 8         # MuJoCo rendering + data loading
mem_gb: 32
timeout_min: 720         # 500k env steps fit in a few hours on a modern GPU
array_parallelism: 64
setup:
  - export MUJOCO_GL=egl
