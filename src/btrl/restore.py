"""Rebuild a finished (or running) training run from its directory: config, agent with its weights, envs.

What `btrl-probe` and `btrl-eval` share: a run directory is `.hydra/config.yaml` + `checkpoints/latest.pt`
(previous.pt as fallback) + `episodes/`. Nothing here trains; the agent comes back in eval mode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from btrl.errors import ConfigError


@dataclass
class RestoredRun:
    """A run's config, its agent (weights loaded, eval mode) and what is needed to make its envs."""

    run_dir: Path
    cfg: DictConfig
    agent: torch.nn.Module
    env_kwargs: dict[str, Any]  # for btrl.envs.make_env, without split and seed
    env_step: int  # of the checkpoint

    def make_env(self, split: str, seed: int):
        """A fresh env of the run's task and background on `split` ('train' or 'eval' videos)."""
        from btrl.envs import make_env

        return make_env(split=split, seed=seed, **self.env_kwargs)


def run_config(run_dir: str | Path) -> DictConfig:
    """The composed config a run was started with (its `.hydra/config.yaml`)."""
    from btrl.config_checks import check_run_dir

    path = check_run_dir(run_dir) / ".hydra" / "config.yaml"
    if not path.exists():
        raise ConfigError(f"{run_dir} has no .hydra/config.yaml: not a btrl run directory")
    return OmegaConf.load(path)


def env_kwargs_of(cfg: DictConfig) -> dict[str, Any]:
    """make_env keyword arguments of a config (the same for training and evaluation envs)."""
    return dict(task=cfg.task.name, background=cfg.background.source, mask=cfg.background.mask,
                grayscale=cfg.background.grayscale, **OmegaConf.to_container(cfg.env, resolve=True))


def build_agent(cfg: DictConfig, action_dim: int, instantiate: Callable = instantiate) -> torch.nn.Module:
    """The agent of a config with fresh weights (world model, objective, behaviour); train.py builds it so too."""
    size = cfg.env.size
    world_model = instantiate(cfg.model)(obs_shape=(3, size, size), action_dim=action_dim,
                                         objective=instantiate(cfg.objective))
    behavior = instantiate(cfg.behavior)(feat_dim=world_model.rssm.feat_dim, action_dim=action_dim)
    return instantiate(cfg.agent)(world_model=world_model, behavior=behavior)


def restore_run(run_dir: str | Path, device: str | torch.device = "cpu") -> RestoredRun:
    """Config and trained agent of a run directory; ConfigError when it holds no readable checkpoint."""
    from btrl.callbacks import load_checkpoint

    run_dir = Path(run_dir)
    cfg = run_config(run_dir)
    checkpoint = load_checkpoint(run_dir)
    if checkpoint is None:
        raise ConfigError(f"{run_dir} has no readable checkpoint (checkpoints/latest.pt or previous.pt)")
    # The RSSM's first layer reads [stoch, action]: the action size without building a simulator. The flat
    # sample is stoch values (Gaussian) or stoch one-hot latents of `classes` classes (categorical).
    stoch_size = int(cfg.model.stoch) * int(cfg.model.get("classes") or 1)
    action_dim = int(checkpoint["agent"]["world_model.rssm.img_in.weight"].shape[1]) - stoch_size
    agent = build_agent(cfg, action_dim)
    agent.load_state_dict(checkpoint["agent"])
    agent.to(device).eval()
    return RestoredRun(run_dir, cfg, agent, env_kwargs_of(cfg), int(checkpoint["counters"]["env_step"]))


def export_policy(run_dir: str | Path, dest: str | Path) -> Path:
    """A run's agent as a small run directory of its own (config + weights + counters), to act, probe or evaluate.

    The optimisers, RNG streams and episodes stay behind (19 MB -> about a third for `experiment=cpu_best`), so a
    trained policy can be kept with the results it produced, e.g. the actor of a benchmark's policy dataset.
    The export cannot resume training: the Trainer refuses it by its `exported_from` key.
    """
    from btrl.callbacks import CHECKPOINT_NAME, Checkpoint, load_checkpoint

    run_dir, dest = Path(run_dir), Path(dest)
    cfg = run_config(run_dir)
    checkpoint = load_checkpoint(run_dir)
    if checkpoint is None:
        raise ConfigError(f"{run_dir} has no readable checkpoint to export")
    (dest / ".hydra").mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, dest / ".hydra" / "config.yaml")
    path = Checkpoint.path(dest, CHECKPOINT_NAME)
    path.parent.mkdir(parents=True, exist_ok=True)
    slim = {"agent": checkpoint["agent"], "counters": checkpoint["counters"], "optimizers": {}, "rng": {},
            "exported_from": run_dir.resolve().name}
    torch.save(slim, path)
    return dest
