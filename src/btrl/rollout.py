"""Playing a trained agent in an env without training: what the Trainer's evaluations and `btrl-eval` share.

It sits below both `btrl.trainer` and `btrl.evaluate` (and imports neither), so the two never import each other.
An evaluation is a function of (agent, env, seed): `play_episodes` reseeds the env on its first episode and plays
on a forked torch RNG seeded with `seed`, so the same seed plays the same episodes, wherever it is called from,
and an evaluation leaves the training's RNG streams where they were.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

EVAL_SEED_OFFSET = 10_000  # a run's evaluations play on seed + 10000: episodes its training never sees


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and every GPU)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def eval_seed(run_seed: int) -> int:
    """The seed of a run's training-time evaluations (and `btrl-eval`'s default)."""
    return int(run_seed) + EVAL_SEED_OFFSET


@torch.no_grad()
def play_episode(agent: torch.nn.Module, env: Any, device: torch.device, record: bool = False,
                 should_stop: Callable[[], bool] = lambda: False,
                 seed: int | None = None) -> tuple[float, np.ndarray | None] | None:
    """One episode of the actor's eval policy: (return, frames (T, H, W, 3) if `record`); None if `should_stop()`.

    seed: reseeds the env's reset (its initial state and background draw); None continues its RNG.
    """
    obs, _ = env.reset(seed=seed)
    state = agent.initial_state(1, device)
    total, done, frames = 0.0, False, []
    while not done:
        if should_stop():
            return None
        if record:
            frames.append(obs)
        action, state = agent.act(torch.as_tensor(obs, device=device)[None], state, explore=False)
        obs, reward, terminated, truncated, _ = env.step(action[0].cpu().numpy())
        total += float(reward)
        done = terminated or truncated
    if record:
        frames.append(obs)  # the last observation too: T = agent steps + 1
    return total, (np.stack(frames) if record else None)


def play_episodes(agent: torch.nn.Module, env: Any, device: torch.device, episodes: int, seed: int,
                  record: int = 0, should_stop: Callable[[], bool] = lambda: False,
                  ) -> tuple[list[float], list[np.ndarray]] | None:
    """`episodes` episodes from `seed`: (returns, frames of the first `record` episodes); None if stopped.

    The env is reset with `seed` once, then continues, and torch draws (the filter's posterior samples, a
    sampled policy) come from a fork seeded with `seed`: episode i is the same for any `episodes` > i.
    """
    device = torch.device(device)
    # Only the generators the agent draws from: forking (or seeding) CUDA's on a CPU run would initialise CUDA.
    cuda = [torch.cuda.current_device() if device.index is None else device.index] if device.type == "cuda" else []
    returns, videos = [], []
    with torch.random.fork_rng(devices=cuda):
        torch.default_generator.manual_seed(seed)
        for index in cuda:
            torch.cuda.default_generators[index].manual_seed(seed)
        for i in range(episodes):
            played = play_episode(agent, env, device, record=i < record, should_stop=should_stop,
                                  seed=seed if i == 0 else None)
            if played is None:
                return None
            returns.append(played[0])
            if played[1] is not None:
                videos.append(played[1])
    return returns, videos
