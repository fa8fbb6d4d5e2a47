"""Hydra entry point `btrl-train`: build every part from the config and hand them to the Trainer.

This is the only module that reads the config; every part below it receives plain arguments.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import warnings
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from btrl.config_checks import check_disk_space, resume_differences, validate
from btrl.errors import ConfigError

# A resumed run writes into its own directory and leaves the .hydra files of its first start alone.
OmegaConf.register_new_resolver("btrl_run_dir", lambda resume, default: resume or default, replace=True)
OmegaConf.register_new_resolver("btrl_output_subdir", lambda resume: None if resume else ".hydra",
                                replace=True)


def _resume_config(run_dir: Path, cfg: DictConfig) -> None:
    """Refuse a resume whose config differs from the run's in a way that matters."""
    saved_path = run_dir / ".hydra" / "config.yaml"
    if not saved_path.exists():
        raise ConfigError(f"resume={run_dir}: not a btrl run directory (no .hydra/config.yaml)")
    diffs = resume_differences(OmegaConf.load(saved_path), cfg)
    if diffs:
        raise ConfigError(f"resume={run_dir}: the config differs from the run's in what matters: "
                          + " | ".join(diffs))


def build(cfg: DictConfig, run_dir: Path):
    """Environments, agent, replay, trainer and loggers for `cfg`; nothing has stepped yet."""
    from btrl.callbacks import load_checkpoint
    from btrl.envs import make_env
    from btrl.loggers import JsonlLogger, Loggers, TensorBoardLogger
    from btrl.replay import EpisodeReplay

    def env(split: str, seed: int):
        return make_env(task=cfg.task.name, background=cfg.background.source, split=split, seed=seed,
                        mask=cfg.background.mask, grayscale=cfg.background.grayscale, **cfg.env)

    train_env = env("train", cfg.seed)
    eval_env = env("eval", cfg.seed + 10_000)
    action_dim = int(train_env.action_space.shape[0])
    size = cfg.env.size
    world_model = instantiate(cfg.model)(obs_shape=(3, size, size), action_dim=action_dim,
                                         objective=instantiate(cfg.objective))
    behavior = instantiate(cfg.behavior)(feat_dim=world_model.rssm.feat_dim, action_dim=action_dim)
    agent = instantiate(cfg.agent)(world_model=world_model, behavior=behavior)
    replay = EpisodeReplay(run_dir / "episodes", capacity_frames=cfg.replay.capacity_frames, seed=cfg.seed)
    replay.load()
    callbacks = [instantiate(c) for c in cfg.callbacks.values() if c is not None]
    trainer = instantiate(cfg.trainer, _partial_=True)(device=cfg.device, callbacks=callbacks)
    checkpoint = load_checkpoint(run_dir) if cfg.resume else None
    resume_step = checkpoint["counters"]["env_step"] if checkpoint else None
    loggers = Loggers([TensorBoardLogger(run_dir / "tb", resume_step),
                       JsonlLogger(run_dir / "metrics.jsonl", resume_step)])
    return trainer, agent, train_env, eval_env, replay, loggers, checkpoint


def _quiet_third_party_logs() -> None:
    # dm_control and PyOpenGL log at INFO on every start (backend choice, a MuJoCo deprecation notice).
    logging.getLogger("absl").setLevel(logging.ERROR)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)


def run(cfg: DictConfig) -> Path:
    """Validate, build and train; returns the run directory."""
    _quiet_third_party_logs()
    validate(cfg)
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.resume:
        run_dir = Path(cfg.resume)
        _resume_config(run_dir, cfg)
    check_disk_space(cfg, run_dir)
    if not torch.cuda.is_available() and cfg.device == "auto" and cfg.model.deter >= 200:
        print("btrl: no GPU found; a full-size run wants one. For a run that learns on a CPU in under an "
              "hour, add experiment=cpu.", file=sys.stderr)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps({
        "objective": HydraConfig.get().runtime.choices.get("objective"), "task": cfg.task.name,
        "background": str(cfg.background.source), "seed": cfg.seed}) + "\n")
    trainer, agent, train_env, eval_env, replay, loggers, checkpoint = build(cfg, run_dir)
    trainer.set_seed(cfg.seed)
    try:
        trainer.fit(agent, train_env, eval_env, replay, loggers, run_dir,
                    action_repeat=cfg.env.action_repeat, checkpoint=checkpoint)
    finally:
        loggers.close()
        train_env.close()
        eval_env.close()
    print(f"btrl: run directory {run_dir} (env steps {trainer.env_step}, updates {trainer.update_step}, "
          f"episodes {trainer.episodes})")
    return run_dir


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> None:
    """Console script `btrl-train`."""
    from btrl.trainer import NonFiniteError

    try:
        run(cfg)
    except (ConfigError, NonFiniteError) as error:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"btrl: error: {error}", file=sys.stderr)
        sys.exit(2 if isinstance(error, ConfigError) else 3)


if __name__ == "__main__":
    warnings.filterwarnings("default")
    main()
