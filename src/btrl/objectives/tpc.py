"""Temporal Predictive Coding (Nguyen et al. 2021): the prior must pick out its own sequence's observation code.

As in VinAIResearch/TPC-tensorflow (`tpc.py`, `losses.py`): the score of a code c under a prior state is the
Gaussian log-density log N(c; prior mean, prior std) — no critic network, no temperature; the code is a
noisy copy (σ = 0.2) of the observation's code; the negatives of sequence i at step t are the priors of the
other sequences at the same step t, and the denominator is a log-mean-exp over them (positive included);
the first `warm_up` = 5 steps are skipped. Its other terms, with TPC's weights:

    consistency  log N(clean code_t; prior_t)             × `consistency` (0.1, TPC's annealed target)
    iid_nce      codes vs noisy codes, same-step negatives × `iid_weight` (1.0; the state-observation MI)
    center       -Σ_d (mean code_d)²                       × `center_weight` (0.01)

The code: TPC's RSSM takes the posterior stochastic state from the embedding alone; btrl's posterior also
sees the GRU state. code='posterior' (default) uses the posterior mean, the state the reward head and the
actor read; code='embed' adds TPC's head (Dense(hidden, ELU) → Dense(stoch)) on the embedding, whose output
the prior must predict but which the rest of the agent does not read. Not included: TPC's RSSM itself
(posterior noise with the prior's std), the annealing schedule of the consistency weight, and dropping the
KL term (set model.kl_scale=0 for TPC's loss, which has none).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from btrl.errors import ConfigError
from btrl.networks import MLP
from btrl.objectives.base import Objective
from btrl.world_model.categorical import CategoricalState

if TYPE_CHECKING:
    from btrl.world_model.rssm import LatentState, RSSMState

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def gaussian_scores(code: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """scores[t, i, j] = log N(code[t, i]; mean[t, j], std[t, j]) for (T, B, S) inputs -> (T, B, B)."""
    z = (code.unsqueeze(2) - mean.unsqueeze(1)) / std.unsqueeze(1)  # (T, B, B, S)
    return (-0.5 * z.pow(2) - std.log().unsqueeze(1) - _HALF_LOG_2PI).sum(-1)


def nce_same_step(scores: Tensor) -> Tensor:
    """Mean over (t, i) of scores[t, i, i] - log mean_j exp scores[t, i, j] (TPC's NCE; to be maximised)."""
    assert scores.dim() == 3 and scores.shape[1] == scores.shape[2], scores.shape
    denominator = torch.logsumexp(scores, -1) - math.log(scores.shape[-1])  # (T, B)
    return (scores.diagonal(dim1=1, dim2=2) - denominator).mean()


class TPCObjective(Objective):
    """TPC's NCE between the prior of step t and a noisy code of o_t, with its consistency term (see module)."""

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 1.0, noise: float = 0.2, warm_up: int = 5, consistency: float = 0.1,
                 iid_weight: float = 1.0, center_weight: float = 0.01, code: str = "posterior",
                 stoch: int = 30, code_units: int = 200, networks: str = "v1") -> None:
        super().__init__(embed_dim, feat_dim, obs_shape, weight=weight, networks=networks)
        for name, value in {"noise": noise, "consistency": consistency, "iid_weight": iid_weight,
                            "center_weight": center_weight}.items():
            if value < 0:
                raise ConfigError(f"objective.{name} must be >= 0, got {value}")
        if noise == 0 and iid_weight > 0:
            raise ConfigError("objective.iid_weight > 0 needs objective.noise > 0 (it is the codes' Gaussian std)")
        if not isinstance(warm_up, int) or warm_up < 0:
            raise ConfigError(f"objective.warm_up must be an integer >= 0, got {warm_up!r}")
        if code not in ("posterior", "embed"):
            raise ConfigError(f"objective.code must be 'posterior' or 'embed', got {code!r}")
        self.noise, self.warm_up, self.consistency = float(noise), warm_up, float(consistency)
        self.iid_weight, self.center_weight, self.code = float(iid_weight), float(center_weight), code
        if code == "embed" and networks == "v3":
            raise ConfigError("objective.code=embed needs Gaussian latents (model=dreamer_v1); categorical latents "
                              "(model=dreamer_v3) use code=posterior")
        self.code_head: nn.Module | None = MLP(embed_dim, stoch, code_units, 1) if code == "embed" else None

    def loss(self, obs: Tensor, embed: Tensor, post: LatentState,
             prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """-(nce + consistency·cons + iid_weight·iid_nce + center_weight·center); metrics per term."""
        B, T = self._check(obs, embed, post, prior)
        if T <= self.warm_up:
            raise ConfigError(f"objective=tpc skips the first {self.warm_up} steps: trainer.batch_length must be "
                              f"longer, got {T}")
        if isinstance(post, CategoricalState):  # model=dreamer_v3
            total, metrics = self._categorical_terms(post, prior)
        else:
            total, metrics = self._gaussian_terms(embed, post, prior)
        return -total, metrics

    def _gaussian_terms(self, embed: Tensor, post: RSSMState, prior: RSSMState) -> tuple[Tensor, dict[str, Tensor]]:
        """TPC's terms for Gaussian latents: codes are the posterior means (or the embed head's), scored by
        the priors' Gaussian densities."""
        clean = self.code_head(embed) if self.code_head is not None else post.mean  # (B, T, S)
        assert clean.shape == prior.mean.shape, (clean.shape, prior.mean.shape)
        clean_t = clean.transpose(0, 1)  # (T, B, S): negatives are the other sequences at the same step
        noisy_t = clean_t + self.noise * torch.randn_like(clean_t)
        mean_t, std_t = prior.mean.transpose(0, 1), prior.std.transpose(0, 1)
        w = self.warm_up
        nce = nce_same_step(gaussian_scores(noisy_t[w:], mean_t[w:], std_t[w:]))
        cons = (-0.5 * ((clean_t[w:] - mean_t[w:]) / std_t[w:]).pow(2) - std_t[w:].log() - _HALF_LOG_2PI).sum(-1).mean()
        total = nce + self.consistency * cons
        metrics = {"objective/nce": nce.detach(), "objective/consistency": cons.detach()}
        if self.iid_weight:
            iid = nce_same_step(gaussian_scores(noisy_t, clean_t, torch.full_like(clean_t, self.noise)))
            total = total + self.iid_weight * iid
            metrics["objective/iid_nce"] = iid.detach()
        if self.center_weight:
            center = -clean.flatten(0, 1).mean(0).pow(2).sum()
            total = total + self.center_weight * center
            metrics["objective/center"] = center.detach()
        return total, metrics

    def _categorical_terms(self, post: LatentState, prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """TPC's terms for categorical latents: the code of o_t is the posterior's class probabilities c (T, B,
        L, C) and its score under a state's distribution p is Σ c · log p, the code's expected log-likelihood.
        The sample is already the code's noise, so `noise` is not used; iid_nce scores codes under the other
        posteriors of the step."""
        if self.code_head is not None:
            raise ConfigError("objective.code=embed needs Gaussian latents (model=dreamer_v1); categorical latents "
                              "use code=posterior")
        w = self.warm_up
        code_t = post.probs.transpose(0, 1)  # (T, B, L, C)
        prior_t = prior.logits.float().log_softmax(-1).transpose(0, 1)  # (T, B, L, C)
        scores = torch.einsum("tilc,tjlc->tij", code_t[w:], prior_t[w:])  # (T - w, B, B)
        nce = nce_same_step(scores)
        cons = scores.diagonal(dim1=1, dim2=2).mean()
        total = nce + self.consistency * cons
        metrics = {"objective/nce": nce.detach(), "objective/consistency": cons.detach()}
        if self.iid_weight:
            post_t = post.logits.float().log_softmax(-1).transpose(0, 1)  # (T, B, L, C)
            iid = nce_same_step(torch.einsum("tilc,tjlc->tij", code_t, post_t))
            total = total + self.iid_weight * iid
            metrics["objective/iid_nce"] = iid.detach()
        if self.center_weight:
            center = -code_t.flatten(2).flatten(0, 1).mean(0).pow(2).sum()
            total = total + self.center_weight * center
            metrics["objective/center"] = center.detach()
        return total, metrics
