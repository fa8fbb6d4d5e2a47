"""DeepMind Control from pixels, with natural-video backgrounds: `make_env` is the entry point."""

from __future__ import annotations

import os

import gymnasium

from btrl.envs.backgrounds import SPLITS, FrameFolders, VideoFiles, get_source, list_videos
from btrl.envs.dmc import TASKS, DMCEnv, list_tasks, resolve_task
from btrl.envs.natural import MASKS, NaturalBackground
from btrl.errors import ConfigError, close_matches

__all__ = ["TASKS", "MASKS", "SPLITS", "make_env", "list_tasks", "list_videos", "resolve_task", "DMCEnv",
           "NaturalBackground", "VideoFiles", "FrameFolders"]


def _check(name: str, value, valid) -> None:
    if value not in valid:
        raise ConfigError(f"unknown {name} {value!r}{close_matches(str(value), [str(v) for v in valid])}; "
                          f"valid: {', '.join(map(str, valid))}")


def make_env(task: str, background: str | os.PathLike = "builtin", split: str = "train", seed: int = 0,
             size: int = 64, action_repeat: int = 2, camera: int = 0, episode_length: int = 1000,
             mask: str = "segmentation", grayscale: bool = False, cache_mb: float = 512) -> gymnasium.Env:
    """A pixel DMC env: obs (size, size, 3) uint8, actions [-1, 1]^n; background 'none', 'builtin' or a path.

    All input is checked (ConfigError) before the simulator is built.
    """
    resolve_task(task)
    _check("split", split, SPLITS)
    clean = str(background) == "none"
    _check("mask", mask, MASKS + ("none",) if clean else MASKS)
    for name, value in (("size", size), ("action_repeat", action_repeat), ("episode_length", episode_length)):
        if int(value) != value or value < 1:
            raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    if cache_mb <= 0:
        raise ConfigError(f"cache_mb must be > 0, got {cache_mb!r}")
    source = None if clean else get_source(background)
    if source is not None:
        source.videos(split)  # a split with no videos fails here, before the simulator is built
    env = DMCEnv(task, seed=seed, size=int(size), action_repeat=int(action_repeat), camera=int(camera),
                 episode_length=int(episode_length), segmentation=not clean and mask == "segmentation")
    if clean:
        return env
    return NaturalBackground(env, source, split=split, mask=mask, grayscale=grayscale, cache_mb=cache_mb,
                             seed=seed)
