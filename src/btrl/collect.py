"""Collection from N environments at once: gymnasium vector envs, one batched `agent.act` per step.

With `num_envs > 1` each env runs in its own worker process (`AsyncVectorEnv`), so rendering and physics of
the N envs overlap with each other and with the policy's forward pass. Finished episodes come back in the
replay's format (see `Collector.step`).
"""

from __future__ import annotations

import dataclasses

import functools
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from btrl.errors import ConfigError
from btrl.noise import ColoredNoise


def env_factories(num_envs: int, seed: int = 0, **make_env_kwargs: Any) -> list[Callable[[], gymnasium.Env]]:
    """`num_envs` picklable `btrl.envs.make_env` factories with seeds seed, seed+1, ..."""
    from btrl.envs import make_env

    if num_envs < 1:
        raise ConfigError(f"num_envs must be a positive integer, got {num_envs}")
    return [functools.partial(make_env, seed=seed + i, **make_env_kwargs) for i in range(num_envs)]


def vector_env(env_fns: Sequence[Callable[[], gymnasium.Env]], asynchronous: bool | None = None,
               context: str = "spawn") -> gymnasium.vector.VectorEnv:
    """Vector env that resets a finished env within the same step (its last obs is in info['final_obs']).

    asynchronous=None: worker processes when there are several envs. 'spawn' workers start clean, without
    the parent's EGL context (a forked GL context is not safe to use).
    """
    asynchronous = len(env_fns) > 1 if asynchronous is None else asynchronous
    if asynchronous:
        return AsyncVectorEnv(env_fns, context=context, autoreset_mode=AutoresetMode.SAME_STEP)
    return SyncVectorEnv(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)


def _extras(info: dict, i: int) -> dict[str, object]:
    """Env i's task state vector and background frame id from a vector env's info, where the env gives them.

    They are kept with the episode (as `state`, `video`, `frame`) for the latent-state probes.
    """
    extras: dict[str, object] = {}
    if info.get("_observation", np.zeros(i + 1, bool))[i]:
        extras["state"] = np.asarray(info["observation"][i], np.float32)
    if info.get("_video", np.zeros(i + 1, bool))[i]:
        extras["video"], extras["frame"] = str(info["video"][i]), int(info["frame"][i])
    return extras


class Collector:
    """Steps a vector env with batched `agent.act` (or random actions) and assembles finished episodes."""

    def __init__(self, envs: gymnasium.vector.VectorEnv, agent: torch.nn.Module, device: torch.device | str = "cpu",
                 seed: int | None = None, reset_seed: int | None = None) -> None:
        """seed: random actions, noise and the envs' first reset; reset_seed: that reset's instead (a resumed run
        gives its own, so its episodes do not repeat the run's first initial states and background draws)."""
        self.envs, self.agent, self.device = envs, agent, torch.device(device)
        self.num_envs = envs.num_envs
        space = envs.single_action_space
        self.action_dim = int(space.shape[0])
        self._low, self._high = space.low, space.high
        self.rng = np.random.default_rng(seed)  # random actions; saved in checkpoints
        # agent.noise_color > 0: the exploring actions' draws are coloured, one sequence per env and episode.
        color = float(getattr(agent, "noise_color", 0.0))
        self.noise = (ColoredNoise(self.num_envs, 2 * self.action_dim, color, seed=None if seed is None else seed + 1)
                      if color > 0 else None)
        obs, info = envs.reset(seed=seed if reset_seed is None else reset_seed)  # (N, H, W, 3)
        self._obs = obs
        self._episodes = [self._new_episode(o, _extras(info, i)) for i, o in enumerate(obs)]
        self._state = agent.initial_state(self.num_envs, self.device)

    def _new_episode(self, obs: np.ndarray, extras: dict[str, object]) -> dict[str, list]:
        episode = {"obs": [obs], "action": [np.zeros(self.action_dim, np.float32)], "reward": [0.0],
                   "is_first": [True], "is_terminal": [False]}
        episode.update({k: [v] for k, v in extras.items()})
        return episode

    def _reset_state(self, done: np.ndarray) -> None:
        """Put the envs that start a new episode back in the agent's initial state (zeros for Dreamer v1's model,
        the learned start for DreamerV3's), as training's filter does at is_first."""
        done_t = torch.as_tensor(done, device=self.device)  # (N,)
        latent, prev_action = self._state
        fresh_latent, fresh_action = self.agent.initial_state(self.num_envs, self.device)

        def reset(old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
            return torch.where(done_t.view(-1, *[1] * (old.dim() - 1)), new.to(old.dtype), old)

        latent = type(latent)(*(reset(getattr(latent, f.name), getattr(fresh_latent, f.name))
                                for f in dataclasses.fields(latent)))
        self._state = (latent, reset(prev_action, fresh_action))

    def step(self, random_action: bool = False) -> list[dict[str, np.ndarray]]:
        """One step of every env; returns the episodes that ended in it, in the replay's format.

        Each episode: obs uint8 (L, H, W, 3); action float32 (L, A), the action that led to obs t (zeros at
        t = 0); reward float32 (L,), 0 at t = 0; is_first, is_terminal bool (L,).
        """
        if random_action:
            action = self.rng.uniform(self._low, self._high, (self.num_envs, self.action_dim)).astype(np.float32)
        else:
            obs_t = torch.as_tensor(self._obs, device=self.device)  # (N, H, W, 3) uint8
            draws = None if self.noise is None else torch.as_tensor(self.noise.sample(), device=self.device)
            action_t, self._state = self.agent.act(obs_t, self._state, explore=True, draws=draws)  # draws (N, 2A)
            action = action_t.cpu().numpy().astype(np.float32)  # (N, A)
        obs, reward, terminated, truncated, info = self.envs.step(action)
        done = np.logical_or(terminated, truncated)
        finished = []
        for i in range(self.num_envs):
            ep = self._episodes[i]
            ep["obs"].append(info["final_obs"][i] if done[i] else obs[i])
            ep["action"].append(action[i])
            ep["reward"].append(float(reward[i]))
            ep["is_first"].append(False)
            ep["is_terminal"].append(bool(terminated[i]))
            for key, value in _extras(info["final_info"] if done[i] else info, i).items():
                ep[key].append(value)
            if done[i]:
                finished.append(self._pack(ep))
                # SAME_STEP: obs[i] and info[...][i] are the new episode's first observation and its info.
                self._episodes[i] = self._new_episode(obs[i], _extras(info, i))
        if done.any():
            self._reset_state(done)
            if self.noise is not None:
                self.noise.reset(done)
        self._obs = obs
        return finished

    @staticmethod
    def _pack(ep: dict[str, list]) -> dict[str, np.ndarray]:
        packed = {"obs": np.stack(ep["obs"]).astype(np.uint8), "action": np.stack(ep["action"]).astype(np.float32),
                  "reward": np.asarray(ep["reward"], np.float32), "is_first": np.asarray(ep["is_first"], bool),
                  "is_terminal": np.asarray(ep["is_terminal"], bool)}
        if "state" in ep:
            packed["state"] = np.stack(ep["state"]).astype(np.float32)
        if "video" in ep:
            packed["video"] = np.asarray(ep["video"], str)
            packed["frame"] = np.asarray(ep["frame"], np.int32)
        return packed

    def close(self) -> None:
        """Close the envs (and their worker processes)."""
        self.envs.close()
