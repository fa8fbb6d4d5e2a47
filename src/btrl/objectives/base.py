"""The interface every representation objective implements; nothing else knows which one is active."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from torch import Tensor, nn

from btrl.errors import ConfigError


class Objective(nn.Module):
    """A representation loss on (obs, embed, feat); owns its extra networks so they join the model optimizer."""

    has_decoder: bool = False

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 1.0) -> None:
        super().__init__()
        if embed_dim <= 0 or feat_dim <= 0:
            raise ConfigError(f"embed_dim and feat_dim must be positive, got {embed_dim}, {feat_dim}")
        if len(obs_shape) != 3 or min(obs_shape) <= 0:
            raise ConfigError(f"obs_shape must be (C, H, W) with positive sizes, got {obs_shape}")
        if weight < 0:
            raise ConfigError(f"objective weight must be >= 0, got {weight}")
        self.embed_dim, self.feat_dim, self.obs_shape = embed_dim, feat_dim, tuple(obs_shape)
        self.weight = float(weight)
        # Set by `recording()` on logging steps: the next loss() keeps what images() needs.
        self.record_images = False

    def _check(self, obs: Tensor, embed: Tensor, feat: Tensor) -> tuple[int, int]:
        """Assert the shared input shapes and return (B, T)."""
        B, T = obs.shape[:2]
        assert obs.shape == (B, T, *self.obs_shape), obs.shape
        assert embed.shape == (B, T, self.embed_dim), embed.shape
        assert feat.shape == (B, T, self.feat_dim), feat.shape
        return B, T

    def loss(self, obs: Tensor, embed: Tensor, feat: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """obs (B, T, C, H, W) in [-0.5, 0.5], embed (B, T, E), feat (B, T, F) -> (loss, metrics)."""
        raise NotImplementedError

    def decode(self, feat: Tensor) -> Tensor:
        """Mean image (..., C, H, W) for features (..., F); only objectives with a decoder have one."""
        raise NotImplementedError(f"{type(self).__name__} has no decoder")

    def images(self) -> dict[str, Tensor]:
        """Diagnostic images of the last recorded loss() call: 'image/...' -> float (C, H, W) in [0, 1]."""
        return {}

    @contextlib.contextmanager
    def recording(self, enabled: bool = True) -> Iterator[None]:
        """Within the block, loss() keeps (small, detached) tensors for images()."""
        previous, self.record_images = self.record_images, enabled
        try:
            yield
        finally:
            self.record_images = previous
