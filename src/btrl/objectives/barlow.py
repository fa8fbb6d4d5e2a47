"""BTRL's objective: Barlow Twins between projections of the observation embedding and the latent feature."""

from __future__ import annotations

import torch
from torch import Tensor

from btrl.errors import ConfigError
from btrl.objectives.base import Objective
from btrl.world_model.networks import MLP


def standardize(z: Tensor, eps: float = 1e-5) -> Tensor:
    """Mean 0, std 1 per dim over the N samples of z (N, D): batch norm without affine parameters."""
    mean = z.mean(0)
    var = z.var(0, unbiased=False)
    return (z - mean) * torch.rsqrt(var + eps)


def barlow_twins_loss(z_a: Tensor, z_b: Tensor, lambd: float) -> tuple[Tensor, Tensor, Tensor]:
    """(on + λ·off, on, off) with C = std(z_a)ᵀ std(z_b) / N, on = Σ(1 - C_ii)², off = Σ_{i≠j} C_ij²."""
    assert z_a.dim() == 2 and z_a.shape == z_b.shape, (z_a.shape, z_b.shape)
    return barlow_terms(cross_correlation(z_a, z_b), lambd)


def barlow_terms(c: Tensor, lambd: float) -> tuple[Tensor, Tensor, Tensor]:
    """(on + λ·off, on, off) of a cross-correlation matrix c (D, D)."""
    diag = c.diagonal()
    on_diag = (1 - diag).pow(2).sum()
    off_diag = c.pow(2).sum() - diag.pow(2).sum()
    return on_diag + lambd * off_diag, on_diag, off_diag


def cross_correlation(z_a: Tensor, z_b: Tensor) -> Tensor:
    """C (D, D) between the standardised columns of z_a and z_b, (N, D) each."""
    return standardize(z_a).T @ standardize(z_b) / z_a.shape[0]


class BarlowTwinsObjective(Objective):
    """Barlow Twins loss between proj_e(embed_t) and proj_s(feat_t) over the B·T samples of a batch."""

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 0.001, lambd: float = 0.01, proj_dim: int = 1000, proj_units: int = 400,
                 proj_layers: int = 1, detach_embed: bool = False, normalize: bool = False) -> None:
        super().__init__(embed_dim, feat_dim, obs_shape, weight=weight)
        if lambd < 0:
            raise ConfigError(f"Barlow Twins lambd must be >= 0, got {lambd}")
        self.lambd, self.proj_dim = float(lambd), proj_dim
        self.detach_embed, self.normalize = detach_embed, normalize
        self.embed_proj = MLP(embed_dim, proj_dim, proj_units, proj_layers)
        self.feat_proj = MLP(feat_dim, proj_dim, proj_units, proj_layers)
        self._last_c: Tensor | None = None

    def loss(self, obs: Tensor, embed: Tensor, feat: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Barlow Twins loss; metrics: objective/on_diag, objective/off_diag."""
        self._check(obs, embed, feat)
        if self.detach_embed:
            # R2-Dreamer-style: the encoder is shaped by the posterior, not pulled towards the projection.
            embed = embed.detach()
        z_obs = self.embed_proj(embed.flatten(0, 1))  # (N, P)
        z_state = self.feat_proj(feat.flatten(0, 1))  # (N, P)
        c = cross_correlation(z_obs, z_state)  # (P, P)
        loss, on_diag, off_diag = barlow_terms(c, self.lambd)
        if self.normalize:
            loss = loss / self.proj_dim
        if self.record_images:
            self._last_c = c.detach()
        return loss, {"objective/on_diag": on_diag.detach(), "objective/off_diag": off_diag.detach()}

    def images(self) -> dict[str, Tensor]:
        """The last recorded cross-correlation matrix, [-1, 1] mapped to [0, 1] (ideal: a white diagonal)."""
        if self._last_c is None:
            return {}
        return {"image/objective/cross_correlation": ((self._last_c.clamp(-1, 1) + 1) / 2).unsqueeze(0)}
