"""The interface every representation objective implements; nothing else knows which one is active."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import TYPE_CHECKING

from torch import Tensor, nn

from btrl.errors import ConfigError

if TYPE_CHECKING:  # objectives read states, they never build them: no import of the world model package
    from btrl.world_model.rssm import LatentState

TARGETS = ("posterior", "prior")
NETWORKS = ("v1", "v3")


class Objective(nn.Module):
    """A representation loss on (obs, embed, post, prior); owns its extra networks (they join the model optimizer).

    post and prior are the RSSM states of every step (B, T, ...): the posterior q(s_t | h_t, o_t) has seen
    o_t, the prior p(s_t | h_t) has not, so an objective can target either.
    """

    has_decoder: bool = False

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 1.0, networks: str = "v1") -> None:
        super().__init__()
        if embed_dim <= 0 or feat_dim <= 0:
            raise ConfigError(f"embed_dim and feat_dim must be positive, got {embed_dim}, {feat_dim}")
        if len(obs_shape) != 3 or min(obs_shape) <= 0:
            raise ConfigError(f"obs_shape must be (C, H, W) with positive sizes, got {obs_shape}")
        if weight < 0:
            raise ConfigError(f"objective weight must be >= 0, got {weight}")
        self.embed_dim, self.feat_dim, self.obs_shape = embed_dim, feat_dim, tuple(obs_shape)
        self.weight = float(weight)
        if networks not in NETWORKS:
            raise ConfigError(f"objective networks must be one of {', '.join(NETWORKS)}, got {networks!r}")
        # Which world model's network style the objective's own networks follow (the world model passes it):
        # v1 (Dreamer v1's plain ReLU/ELU layers) or v3 (DreamerV3's normalised SiLU layers).
        self.networks = networks
        # Set by `recording()` on logging steps: the next loss() keeps what images() needs.
        self.record_images = False

    def _check(self, obs: Tensor, embed: Tensor, post: LatentState, prior: LatentState) -> tuple[int, int]:
        """Assert the shared input shapes and return (B, T)."""
        B, T = obs.shape[:2]
        assert obs.shape == (B, T, *self.obs_shape), obs.shape
        assert embed.shape == (B, T, self.embed_dim), embed.shape
        for state in (post, prior):
            assert tuple(state.shape) == (B, T), state.shape
            assert state.deter.shape[-1] + state.stoch.shape[-1] == self.feat_dim, state.deter.shape
        return B, T

    def loss(self, obs: Tensor, embed: Tensor, post: LatentState,
             prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """obs (B, T, C, H, W) in [-0.5, 0.5], embed (B, T, E), post/prior states (B, T, ...) -> (loss, metrics)."""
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


def check_target(target: str) -> str:
    """'posterior' or 'prior', else ConfigError."""
    if target not in TARGETS:
        raise ConfigError(f"objective.target must be one of {', '.join(TARGETS)}, got {target!r}")
    return target


class NoObjective(Objective):
    """`objective=none`: no representation loss, the latent is shaped by reward + KL alone (the control)."""

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 0.0, networks: str = "v1") -> None:
        super().__init__(embed_dim, feat_dim, obs_shape, weight=weight, networks=networks)

    def loss(self, obs: Tensor, embed: Tensor, post: LatentState,
             prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """A zero that keeps the loss dict's keys (and the graph's dtype) as the other objectives do."""
        self._check(obs, embed, post, prior)
        return embed.new_zeros(()), {}
