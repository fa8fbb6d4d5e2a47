# The SLURM code path (submitit) run on this machine: what the tests use, and a way to debug a
# btrl_slurm sweep without a cluster. Every job of the sweep starts at once, each with
# `cpus_per_task` torch threads; for a local sweep of many jobs use hydra/launcher=joblib instead.
#
# Written out in full rather than `defaults: [submitit_local]` because that structured config has no
# `setup` key, which submitit's local executor does support (the launcher passes it through as
# local_setup).
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60
cpus_per_task: 1
gpus_per_node: 0
tasks_per_node: 1
mem_gb: null
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
setup:
  - export MUJOCO_GL=${oc.env:MUJOCO_GL,egl}
  - export OMP_NUM_THREADS=${hydra.launcher.cpus_per_task}
