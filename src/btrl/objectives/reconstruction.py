"""Dreamer's objective: reconstruct the pixels from the latent feature (v1: Normal, σ = 1; v3: summed squared error)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from btrl.networks import ConvDecoder, NormConvDecoder
from btrl.objectives.base import Objective

if TYPE_CHECKING:
    from btrl.world_model.rssm import LatentState


class ReconstructionObjective(Objective):
    """-log N(obs; decoder(feat), 1) (v1) or Σ (obs - decoder(feat))² (v3), summed over pixels, mean over (B, T)."""

    has_decoder = True

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 1.0, networks: str = "v1", depth: int = 32, num_images: int = 4) -> None:
        super().__init__(embed_dim, feat_dim, obs_shape, weight=weight, networks=networks)
        channels, height, width = self.obs_shape
        assert height == width, "the decoder makes square images"
        decoder = NormConvDecoder if self.networks == "v3" else ConvDecoder
        self.decoder = decoder(feat_dim, depth=depth, out_channels=channels, size=height)
        self.num_images = num_images
        self._last: Tensor | None = None

    def decode(self, feat: Tensor) -> Tensor:
        """Mean image (..., C, H, W) in about [-0.5, 0.5]."""
        return self.decoder(feat)

    def loss(self, obs: Tensor, embed: Tensor, post: LatentState,
             prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """Pixel negative log-likelihood of the posterior feature's image; metrics: objective/mse (per pixel)."""
        self._check(obs, embed, post, prior)
        mean = self.decoder(post.feat)  # (B, T, C, H, W)
        sq = (obs - mean).pow(2).sum((2, 3, 4))  # (B, T); sum, not flatten: no copy of channels_last images
        if self.networks == "v3":
            nll = sq.mean()  # DreamerV3: the squared error summed over H × W × C (the same on [0, 1] pixels)
        else:
            nll = 0.5 * sq.mean() + 0.5 * math.log(2 * math.pi) * mean[0, 0].numel()
        if self.record_images:
            # stack copies, so only these few frames (not the whole batch of reconstructions) stay alive.
            n = self.num_images
            self._last = torch.stack([obs[:n, 0], mean[:n, 0]], 1).detach()  # (n, 2, C, H, W)
        return nll, {"objective/mse": sq.mean().detach() / mean[0, 0].numel()}

    def images(self) -> dict[str, Tensor]:
        """Truth (top row) over reconstruction (bottom row) of a few frames."""
        if self._last is None:
            return {}
        pair = (self._last + 0.5).clamp(0, 1)  # (n, 2, C, H, W)
        n, _, c, h, w = pair.shape
        grid = pair.permute(2, 1, 3, 0, 4).reshape(c, 2 * h, n * w)  # (C, 2H, nW)
        return {"image/objective/reconstruction": grid}
