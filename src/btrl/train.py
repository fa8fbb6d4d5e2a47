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
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from btrl.config_checks import (check_disk_space, check_overrides, check_run_dir, resume_differences,
                                validate)
from btrl.errors import ConfigError

# A resumed run writes into its own directory and leaves the .hydra files of its first start alone.
OmegaConf.register_new_resolver("btrl_run_dir", lambda resume, default: resume or default, replace=True)
OmegaConf.register_new_resolver("btrl_output_subdir", lambda resume: None if resume else ".hydra",
                                replace=True)


def _resume_config(run_dir: Path, cfg: DictConfig) -> None:
    """Refuse a resume whose config differs from the run's in a way that matters."""
    saved_path = check_run_dir(run_dir) / ".hydra" / "config.yaml"
    diffs = resume_differences(OmegaConf.load(saved_path), cfg)
    if diffs:
        raise ConfigError(f"resume={run_dir}: the config differs from the run's in what matters: "
                          + " | ".join(diffs))


def _instantiate(node: DictConfig, **kwargs):
    """hydra's instantiate, with a ConfigError raised inside a constructor passed on as itself."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as error:
        if isinstance(error.__cause__, ConfigError):
            raise error.__cause__ from None
        raise ConfigError(str(error).strip().splitlines()[0]) from error


def build(cfg: DictConfig, run_dir: Path):
    """Environments, agent, replay, trainer and loggers for `cfg`; nothing has stepped yet."""
    from btrl.callbacks import load_checkpoint
    from btrl.collect import env_factories, vector_env
    from btrl.envs import make_env
    from btrl.loggers import JsonlLogger, Loggers, TensorBoardLogger
    from btrl.replay import EpisodeReplay

    env_kwargs = dict(task=cfg.task.name, background=cfg.background.source, mask=cfg.background.mask,
                      grayscale=cfg.background.grayscale, **cfg.env)

    # The parts that need no simulator first, so their bad input fails before an EGL context exists.
    callbacks = [_instantiate(c) for c in cfg.callbacks.values() if c is not None]
    trainer = _instantiate(cfg.trainer, _partial_=True)(device=cfg.device, callbacks=callbacks)
    envs = []
    try:
        # Training envs as a vector env: one in this process, or trainer.num_envs worker processes.
        envs.append(vector_env(env_factories(cfg.trainer.num_envs, seed=cfg.seed, split="train", **env_kwargs)))
        envs.append(make_env(split="eval", seed=cfg.seed + 10_000, **env_kwargs))
        train_env, eval_env = envs
        action_dim = int(train_env.single_action_space.shape[0])
        size = cfg.env.size
        world_model = _instantiate(cfg.model)(obs_shape=(3, size, size), action_dim=action_dim,
                                             objective=_instantiate(cfg.objective))
        behavior = _instantiate(cfg.behavior)(feat_dim=world_model.rssm.feat_dim, action_dim=action_dim)
        agent = _instantiate(cfg.agent)(world_model=world_model, behavior=behavior)
        replay = EpisodeReplay(run_dir / "episodes", capacity_frames=cfg.replay.capacity_frames, seed=cfg.seed)
        replay.load()
        checkpoint = load_checkpoint(run_dir) if cfg.resume else None
        # Without a readable checkpoint a resume starts over on the reloaded episodes: old metrics are dropped.
        resume_step = checkpoint["counters"]["env_step"] if checkpoint else (0 if cfg.resume else None)
        loggers = Loggers([TensorBoardLogger(run_dir / "tb", resume_step),
                           JsonlLogger(run_dir / "metrics.jsonl", resume_step)])
    except BaseException:
        for opened in envs:
            opened.close()
        raise
    return trainer, agent, train_env, eval_env, replay, loggers, checkpoint


def _quiet_third_party_logs() -> None:
    # dm_control and PyOpenGL log at INFO on every start (backend choice, a MuJoCo deprecation notice).
    logging.getLogger("absl").setLevel(logging.ERROR)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)


def run(cfg: DictConfig) -> Path:
    """Validate, build and train; returns the run directory."""
    from btrl.trainer import seed_everything

    _quiet_third_party_logs()
    validate(cfg)
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.resume:
        run_dir = Path(cfg.resume)
        _resume_config(run_dir, cfg)
    check_disk_space(cfg, run_dir)
    if not torch.cuda.is_available() and cfg.device == "auto" and cfg.model.deter >= 200:
        print("btrl: no GPU found; a full-size run wants one. For a small model sized for a CPU (about an "
              "hour), add experiment=cpu.", file=sys.stderr)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps({
        "objective": HydraConfig.get().runtime.choices.get("objective"), "task": cfg.task.name,
        "background": str(cfg.background.source), "seed": cfg.seed}) + "\n")
    seed_everything(cfg.seed)  # before build: the initial weights come from torch's RNG
    trainer, agent, train_env, eval_env, replay, loggers, checkpoint = build(cfg, run_dir)
    trainer.set_seed(cfg.seed)
    try:
        trainer.fit(agent, train_env, eval_env, replay, loggers, run_dir,
                    action_repeat=cfg.env.action_repeat, checkpoint=checkpoint)
    finally:
        loggers.close()
        train_env.close()
        eval_env.close()
    stopped = f"stopped by a signal (continue with resume={run_dir}); " if trainer.should_stop else ""
    print(f"btrl: {stopped}run directory {run_dir} (env steps {trainer.env_step}, updates {trainer.update_step}, "
          f"episodes {trainer.episodes})")
    return run_dir


def _fail(error: BaseException) -> None:
    """One line on stderr and a non-zero exit; the traceback only with HYDRA_FULL_ERROR=1."""
    from btrl.trainer import NonFiniteError

    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise error
    print(f"btrl: error: {error}", file=sys.stderr)
    sys.exit(3 if isinstance(error, NonFiniteError) else 2)


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    from btrl.trainer import NonFiniteError

    try:
        run(cfg)
    except (ConfigError, NonFiniteError) as error:
        _fail(error)
    except MissingMandatoryValue as error:
        _fail(ConfigError(f"{error.full_key} is not set (give {error.full_key}=...)"))


def precheck(args: list[str]) -> None:
    """Before Hydra makes a run directory: the command line composes, and (one run) its values are valid."""
    cfg = check_overrides(args)
    if cfg is None or "-m" in args or "--multirun" in args:
        return
    validate(cfg)
    if cfg.resume:
        check_run_dir(cfg.resume)


def main() -> None:
    """Console script `btrl-train`."""
    try:
        precheck(sys.argv[1:])
    except ConfigError as error:
        _fail(error)
    _hydra_main()


if __name__ == "__main__":
    warnings.filterwarnings("default")
    main()
