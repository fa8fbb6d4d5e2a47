"""CVRL's objective: InfoNCE between the latent feature and the observation embedding."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from btrl.networks import MLP
from btrl.objectives.base import Objective, check_target

if TYPE_CHECKING:
    from btrl.world_model.rssm import LatentState


def info_nce_loss(scores: Tensor) -> Tensor:
    """Mean over rows of -log softmax(row)[i] for an (N, N) score matrix whose diagonal holds the positives."""
    assert scores.dim() == 2 and scores.shape[0] == scores.shape[1], scores.shape
    return (torch.logsumexp(scores, 1) - scores.diagonal()).mean()


class InfoNCEObjective(Objective):
    """Score f(s, o) = g(feat) · h(embed); every other (B·T) observation of the batch is a negative."""

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 1.0, dim: int = 200, feat_units: int = 200, embed_units: int = 400,
                 head_activation: bool = True, target: str = "posterior", networks: str = "v1") -> None:
        super().__init__(embed_dim, feat_dim, obs_shape, weight=weight, networks=networks)
        # CVRL's critic: feat -> Dense(200) -> Dense(200), embed -> Dense(400) -> Dense(200), ELU after every
        # layer, the last included (`obs_enc2`, `state_merge2` in CVRL's models.py); head_activation=False
        # ends both heads with a linear layer (btrl before this correction).
        self.feat_net = MLP(feat_dim, dim, feat_units, 1, out_act=head_activation)
        self.embed_net = MLP(embed_dim, dim, embed_units, 1, out_act=head_activation)
        self.target = check_target(target)

    def loss(self, obs: Tensor, embed: Tensor, post: LatentState,
             prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """InfoNCE over all B·T pairs; metrics: objective/accuracy (positive scored highest in its row)."""
        self._check(obs, embed, post, prior)
        feat = (post if self.target == "posterior" else prior).feat  # (B, T, F)
        f = self.feat_net(feat.flatten(0, 1))  # (N, dim)
        e = self.embed_net(embed.flatten(0, 1))  # (N, dim)
        scores = f @ e.T  # (N, N): row i scores state i against every observation
        loss = info_nce_loss(scores)
        with torch.no_grad():
            target = torch.arange(scores.shape[0], device=scores.device)
            accuracy = (scores.argmax(1) == target).float().mean()
        return loss, {"objective/accuracy": accuracy, "objective/positive_score": scores.diagonal().mean().detach()}
