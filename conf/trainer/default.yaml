# Schedules count environment frames (action repeat included), as the papers do.
_target_: btrl.trainer.Trainer
steps: 500000
prefill: 5000
train_every: 1000      # env steps between bursts of updates
train_ratio: 0.1       # updates per env step: 100 updates per 1000 env steps
pretrain: 0            # extra updates on the prefill data before the policy first collects
batch_size: 50
batch_length: 50
behavior_updates: 1    # actor-critic updates per world-model update (the extra ones imagine again from its batch)
log_every: 100         # updates
precision: "32"        # bf16 (autocast) or auto (bf16 where the hardware computes in it)
max_nonfinite: 10      # consecutive skipped updates before the run stops
num_envs: 1            # parallel training envs (worker processes when > 1)
# CUDA only (nothing changes on a CPU): TF32 matmuls/convolutions and cuDNN's autotuner, both faster; turn both
# off (trainer.tf32=false trainer.cudnn_benchmark=false) for runs that repeat bit for bit.
tf32: true
cudnn_benchmark: true
