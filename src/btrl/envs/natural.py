"""Composites natural-video frames behind the agent of a DMCEnv; each episode draws a video of one split.

Masks: `segmentation` (exact: skybox + floor geom from the renderer's segmentation), `red_key` (CVRL:
foreground where R > 100) and `blue_key` (TPC / DreamerPro: background where B > G and B > R).
"""

from __future__ import annotations

import gymnasium
import numpy as np

from btrl.envs.backgrounds import Source, load_frames
from btrl.envs.dmc import DMCEnv

MASKS = ("segmentation", "red_key", "blue_key")


def key_mask(obs: np.ndarray, mask: str) -> np.ndarray:
    """(H, W) bool background mask of a clean (H, W, 3) uint8 render by a colour key."""
    if mask == "red_key":
        return obs[..., 0] <= 100
    if mask == "blue_key":
        r, g, b = obs[..., 0], obs[..., 1], obs[..., 2]
        return (b > g) & (b > r)
    raise ValueError(f"not a colour key: {mask!r}")


class NaturalBackground(gymnasium.Wrapper):
    """Replaces the background of `env`'s observations by frames of a video drawn per episode from `split`.

    The video advances one frame per agent step and loops; its start frame is drawn with the video.
    info["video"] is the video's id, info["frame"] the frame index shown. With `clean_obs_in_info` (off by
    default, so a vector env does not ship a second frame every step) info["clean_obs"] is the render before
    compositing: the same physics on the clean background, e.g. for a policy that acts on clean frames while
    the natural ones are recorded (benchmarks/bench_repr.py --policy-run).
    """

    def __init__(self, env: DMCEnv, source: Source, split: str = "train", mask: str = "segmentation",
                 grayscale: bool = False, cache_mb: float = 512, seed: int = 0, clean_obs_in_info: bool = False):
        super().__init__(env)
        self.clean_obs_in_info = clean_obs_in_info
        if mask not in MASKS:
            raise ValueError(f"unknown mask {mask!r}")
        self.source = source
        self.split = split
        self.videos = tuple(source.videos(split))
        self.mask = mask
        self.grayscale = grayscale
        self.cache_mb = cache_mb
        self._rng = np.random.default_rng(seed)
        self.video: str | None = None
        self.frames: np.ndarray | None = None  # (N, H, W, C) uint8 of the current episode's video
        self.frame_index = 0
        self._last_obs: np.ndarray | None = None

    def _composite(self, obs: np.ndarray, info: dict) -> tuple[np.ndarray, dict]:
        if self.mask == "segmentation":
            background = self.env.unwrapped.background_mask
        else:
            background = key_mask(obs, self.mask)
        frame = self.frames[self.frame_index]  # (H, W, C), C = 1 broadcasts when grayscale
        self._last_obs = np.where(background[..., None], frame, obs)
        info["video"], info["frame"] = self.video, self.frame_index
        if self.clean_obs_in_info:
            info["clean_obs"] = obs  # (H, W, 3) uint8: the render, a fresh array each step
        return self._last_obs, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the task and draw this episode's video and start frame."""
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.video = self.videos[int(self._rng.integers(len(self.videos)))]
        self.frames = load_frames(self.source, self.video, self.split, obs.shape[0], self.grayscale,
                                  self.cache_mb)
        self.frame_index = int(self._rng.integers(len(self.frames)))
        return self._composite(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.frame_index = (self.frame_index + 1) % len(self.frames)
        obs, info = self._composite(obs, info)
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The last (composited) observation."""
        return self._last_obs
