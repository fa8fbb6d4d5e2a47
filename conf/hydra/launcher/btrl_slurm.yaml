# SLURM through hydra-submitit-launcher (pip install 'btrl[cluster]'): one job per run, one GPU each.
#   btrl-train -m experiment=paper_main hydra/launcher=btrl_slurm hydra.launcher.partition=gpu
# Anything of submitit's SLURM launcher can be set the same way (account, qos, constraint, mem_gb, ...).
defaults:
  - submitit_slurm

partition: null          # your cluster's GPU partition; null: the cluster's default
gpus_per_node: 1
tasks_per_node: 1
cpus_per_task: 8         # MuJoCo rendering + data loading
mem_gb: 32
timeout_min: 720         # 500k env steps fit in a few hours on a modern GPU
array_parallelism: 64    # jobs of the array running at once
setup:
  - export MUJOCO_GL=egl
  # The job's GPU renders too: CUDA's ordinals follow the bus (nvidia-smi's order), and btrl-train sets
  # MUJOCO_EGL_DEVICE_ID to the EGL device of its training GPU (EGL's order need not be CUDA's; a value
  # exported here or in your environment stands).
  - export CUDA_DEVICE_ORDER=PCI_BUS_ID
  # torch's CPU threads = the CPUs SLURM gave the job (not the whole node's).
  - export OMP_NUM_THREADS=${hydra.launcher.cpus_per_task}
