env:
  size: 64
  action_repeat: 2
  camera: 0
  episode_length: 1000
  cache_mb: 512
task:
  name: cartpole_swingup
background:
  source: none
  mask: none
  grayscale: false
model:
  _target_: btrl.world_model.WorldModel
  _partial_: true
  cnn_depth: 16
  deter: 128
  stoch: 30
  hidden: 128
  reward_units: 200
  reward_layers: 2
  min_std: 0.1
  free_nats: 1.0
  kl_scale: 1.0
  reward_scale: 1.0
  kl_balance: dreamerv3
  free_nats_mode: step
objective:
  _target_: btrl.objectives.ReconstructionObjective
  _partial_: true
  weight: 1.0
  depth: ${model.cnn_depth}
behavior:
  _target_: btrl.behavior.DreamerV3Behavior
  _partial_: true
  horizon: 15
  gamma: 0.99
  lambda_: 0.95
  actor_units: 128
  actor_layers: 3
  critic_units: 128
  critic_layers: 2
  min_std: 0.1
  max_std: 1.0
  actor_entropy: 0.0003
  actor_grad: reinforce
  actor_mean_reg: 0.01
  bins: 255
  critic_twohot: symlog
  slow_critic_rate: 0.02
  slow_critic_reg: 1.0
  slow_target: false
  return_decay: 0.99
  return_low: 5.0
  return_high: 95.0
  return_floor: 1.0
  replay_value: 0.3
  eval_policy: sample
trainer:
  _target_: btrl.trainer.Trainer
  steps: 50000
  prefill: 5000
  train_every: 1000
  train_ratio: 0.1
  pretrain: 0
  batch_size: 8
  batch_length: 32
  behavior_updates: 1
  log_every: 50
  precision: auto
  max_nonfinite: 10
  num_envs: 1
  tf32: true
  cudnn_benchmark: true
callbacks:
  evaluate:
    _target_: btrl.callbacks.Evaluate
    every: 5000
    episodes: 2
    extra_policies:
    - mean
  checkpoint:
    _target_: btrl.callbacks.Checkpoint
    every: 10000
  log_video:
    _target_: btrl.callbacks.LogVideo
    every: 50000
    fps: 20
    length: 50
  progress:
    _target_: btrl.callbacks.ProgressBar
  collapse_watch:
    _target_: btrl.callbacks.CollapseWatch
    max_rank: 1.1
  probe:
    _target_: btrl.probe.Probe
    every: 10000
    episodes: 2
    train_episodes: 8
    horizons:
    - 1
    - 15
logger:
  wandb: null
seed: 3
device: auto
resume: null
agent:
  _target_: btrl.agent.Agent
  _partial_: true
  model_lr: 0.0006
  actor_lr: 0.0003
  critic_lr: 0.001
  actor_lr_end: null
  adam_eps: 1.0e-07
  grad_clip: 100.0
  model_eps: null
  actor_eps: null
  critic_eps: null
  model_clip: null
  actor_clip: null
  critic_clip: null
  expl_noise: 0.3
  noise_color: 1
  compile: false
  compile_mode: null
replay:
  capacity_frames: 200000
