"""Checks of a composed config that run before any environment starts, each failing in one line."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from btrl.errors import ConfigError

POSITIVE_INTS = [
    "env.size", "env.action_repeat", "env.episode_length",
    "model.cnn_depth", "model.deter", "model.stoch", "model.hidden", "model.reward_units",
    "model.reward_layers", "behavior.horizon", "behavior.actor_units", "behavior.actor_layers",
    "behavior.critic_units", "behavior.critic_layers", "objective.proj_dim", "objective.depth",
    "trainer.steps", "trainer.train_every", "trainer.batch_size", "trainer.batch_length",
    "trainer.log_every", "replay.capacity_frames",
]
NON_NEGATIVE = ["objective.weight", "objective.lambd", "model.free_nats", "model.kl_scale",
                "agent.expl_noise", "trainer.prefill"]
POSITIVE = ["agent.model_lr", "agent.actor_lr", "agent.critic_lr", "agent.grad_clip", "trainer.train_ratio"]
# What makes a resumed run a different experiment: these must match the run being resumed.
MUST_MATCH_ON_RESUME = ["task", "background", "env.size", "env.action_repeat", "env.episode_length",
                        "env.camera", "model", "objective", "behavior", "seed"]


def _select(cfg: DictConfig, key: str) -> Any:
    return OmegaConf.select(cfg, key, default=None)


def validate(cfg: DictConfig) -> None:
    """Raise ConfigError for the first bad value, naming the key and what is valid."""
    for key in POSITIVE_INTS:
        value = _select(cfg, key)
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value <= 0):
            raise ConfigError(f"{key} must be a positive integer, got {value!r}")
    for key in NON_NEGATIVE:
        value = _select(cfg, key)
        if value is not None and (not isinstance(value, (int, float)) or value < 0):
            raise ConfigError(f"{key} must be a number >= 0, got {value!r}")
    for key in POSITIVE:
        value = _select(cfg, key)
        if value is not None and (not isinstance(value, (int, float)) or value <= 0):
            raise ConfigError(f"{key} must be a positive number, got {value!r}")
    if cfg.env.episode_length % cfg.env.action_repeat:
        raise ConfigError(f"env.episode_length ({cfg.env.episode_length}) must be a multiple of "
                          f"env.action_repeat ({cfg.env.action_repeat})")
    frames = cfg.env.episode_length // cfg.env.action_repeat + 1
    if cfg.trainer.batch_length > frames:
        raise ConfigError(f"trainer.batch_length ({cfg.trainer.batch_length}) is longer than an episode "
                          f"({frames} frames = env.episode_length / env.action_repeat + 1)")
    source = str(cfg.background.source)
    if source not in ("none", "builtin") and not Path(source).expanduser().exists():
        raise ConfigError(f"background.source {source!r} does not exist (use 'none', 'builtin', or a folder "
                          f"of videos or frame folders)")


def check_disk_space(cfg: DictConfig, run_dir: Path) -> None:
    """Refuse to start when the replay cannot fit on the disk of the run directory."""
    frames = min(cfg.trainer.steps // cfg.env.action_repeat, cfg.replay.capacity_frames)
    needed = frames * (cfg.env.size ** 2 * 3 + 64)  # pixels + the small per-step arrays
    probe = run_dir
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < needed:
        raise ConfigError(f"not enough disk space for the replay under {run_dir}: needs about "
                          f"{needed / 2**30:.2f} GiB, {free / 2**30:.2f} GiB free (lower trainer.steps or "
                          f"replay.capacity_frames, or choose another hydra.run.dir)")


def resume_differences(saved: DictConfig, current: DictConfig) -> list[str]:
    """Keys that matter and differ between a run's saved config and the one asked for now."""
    diffs = []
    for key in MUST_MATCH_ON_RESUME:
        old, new = _select(saved, key), _select(current, key)
        old = OmegaConf.to_container(old, resolve=True) if isinstance(old, DictConfig) else old
        new = OmegaConf.to_container(new, resolve=True) if isinstance(new, DictConfig) else new
        if old != new:
            diffs.append(_describe(key, old, new))
    return diffs


def _describe(key: str, old: Any, new: Any) -> str:
    if isinstance(old, dict) and isinstance(new, dict):
        parts = [f"{key}.{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new))
                 if old.get(k) != new.get(k)]
        return "; ".join(parts)
    return f"{key}: {old!r} -> {new!r}"
