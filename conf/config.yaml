# btrl — the main job: BTRL on natural-background cheetah_run with the built-in footage.
# Every part is a group; `btrl-train objective=dreamer task=walker_run seed=1` swaps them.
defaults:
  - env: dmc
  - task: cheetah_run
  - background: builtin
  - model: dreamer_v1
  - objective: btrl
  - behavior: dreamer_v1
  - trainer: default
  - callbacks: default
  - logger: tensorboard     # logger=wandb adds Weights & Biases
  - _self_
  - optional experiment: null
  - override hydra/job_logging: btrl   # <run>/train.log: progress, evaluations, checkpoints

seed: 0
# auto: CUDA when present, else CPU.
device: auto
# A run directory to continue (`btrl-train resume=runs/2026-01-01/12-00-00`).
resume: null

agent:
  _target_: btrl.agent.Agent
  _partial_: true  # world_model and behavior are built at run time
  model_lr: 6.0e-4
  actor_lr: 8.0e-5
  critic_lr: 8.0e-5
  actor_lr_end: null  # a rate: the actor's is annealed linearly from actor_lr to it by the last update
  adam_eps: 1.0e-7  # the Keras default Dreamer used
  grad_clip: 100.0
  # Each optimizer's own Adam eps and gradient-norm clip; null: the shared adam_eps / grad_clip above.
  # DreamerV3 (2023): model 1e-8 and 1000, actor and critic 1e-5 and 100.
  model_eps: null
  actor_eps: null
  critic_eps: null
  model_clip: null
  actor_clip: null
  critic_clip: null
  expl_noise: 0.3
  # β of the exploring actions' noise spectrum (btrl/noise.py): 0 white, a fresh draw every step (Dreamer);
  # 1 pink (Eberhard et al. 2023), draws that persist long enough to swing cartpole's pole up.
  noise_color: 0.0
  # torch.compile the RSSM filter step and the imagination step (seconds to compile, eager if it fails).
  compile: false
  compile_mode: null  # torch.compile's mode; only the default (null) is tested

replay:
  capacity_frames: 1000000

hydra:
  help:  # `btrl-train --help`: what it does first, then Hydra's groups and the composed config
    app_name: btrl-train
    header: |
      btrl-train: train a Dreamer-style agent on a DeepMind Control task from pixels. A world model with a
      representation objective (BTRL's Barlow Twins by default; objective=dreamer, cvrl, ...) learns from
      replayed episodes; an actor-critic learns in its imagination. Every part is a config group below.

      Examples:
        btrl-train experiment=smoke                        # seconds on a CPU: checks the install
        btrl-train experiment=cpu task=cartpole_swingup    # a small model sized for one CPU core
        btrl-train objective=dreamer task=walker_run seed=1
        btrl-train resume=<run directory>                  # continue a stopped run where it stopped

      A run writes runs/<date>/<time>_<objective>_<task>_s<seed>/: train.log, run.json, metrics.jsonl, tb/
      (TensorBoard), checkpoints/, videos/. Bad input stops before training with one `btrl: error:` line.
    footer: |
      Hydra's own options: btrl-train --hydra-help
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Choose one option of a group with group=option (e.g. objective=dreamer)

      $APP_CONFIG_GROUPS

      == Config ==
      Override any key with key=value (e.g. trainer.steps=100000)

      $CONFIG

      ${hydra.help.footer}
  job:
    chdir: false
  output_subdir: ${btrl_output_subdir:${resume}}
  run:
    dir: ${btrl_run_dir:${resume},runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${hydra.runtime.choices.objective}_${task.name}_s${seed}}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
