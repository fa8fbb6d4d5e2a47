"""BTRL's objective: Barlow Twins between projections of the observation embedding and the latent feature.

Two forms share this file: the report's (two MLP projectors of `proj_dim`, both sides trained, weight 1e-3,
λ 1e-2) and R2-Dreamer's (`objective=btrl_r2`: one bias-free linear projector from the feature to the
embedding size, the embedding raw and detached, weight 0.05, λ 5e-4). Either can contrast the embedding of
o_t with the posterior (which has seen o_t) or with the prior p(s_t | s_{t-1}, a_{t-1}) (which has not).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from btrl.errors import ConfigError
from btrl.networks import MLP
from btrl.objectives.base import Objective, check_target

if TYPE_CHECKING:
    from btrl.world_model.rssm import LatentState

FLOORS = ("relative", "absolute")


def standardize(z: Tensor, eps: float = 1e-5, floor: str = "absolute", std_eps: bool = False) -> Tensor:
    """Mean 0, std 1 per dim over the N samples of z (N, D): batch norm without affine parameters.

    std_eps=False: (z - mean) / sqrt(var + eps), batch norm's form (biased variance), the report's.
    std_eps=True: (z - mean) / (std + eps) with the unbiased std, R2-Dreamer's form.
    floor='absolute' uses eps as given. When the input's own variance is ~eps (a freshly initialised
    encoder's embedding has per-dim variance ~5e-6 against batch norm's 1e-5), eps dominates, the
    "standardised" dims have std well below 1 and C_ii is capped far from 1. floor='relative' scales eps by
    the mean variance (or std) over dims, detached, so the floor is the same fraction of any input scale.
    """
    if floor not in FLOORS:
        raise ValueError(f"floor must be one of {FLOORS}, got {floor!r}")
    mean = z.mean(0)
    if std_eps:
        std = z.std(0, unbiased=True)
        if floor == "relative":
            eps = eps * std.mean().detach() + torch.finfo(std.dtype).tiny
        return (z - mean) / (std + eps)
    var = z.var(0, unbiased=False)
    if floor == "relative":
        eps = eps * var.mean().detach() + torch.finfo(var.dtype).tiny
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


def cross_correlation(z_a: Tensor, z_b: Tensor, eps: float = 1e-5, floor: str = "absolute",
                      std_eps: bool = False) -> Tensor:
    """C (D, D) between the standardised columns of z_a and z_b, (N, D) each (see `standardize`)."""
    return standardize(z_a, eps, floor, std_eps).T @ standardize(z_b, eps, floor, std_eps) / z_a.shape[0]


class BarlowTwinsObjective(Objective):
    """Barlow Twins loss between proj_e(embed_t) and proj_s(feat_t) over the B·T samples of a batch.

    form='report': MLP projectors on both sides (proj_dim outputs). form='r2': R2-Dreamer's — one bias-free
    linear map feat -> embed size, the embedding side itself (no projector), standardised with the unbiased
    std. target: 'posterior' or 'prior' feature of step t.
    """

    def __init__(self, embed_dim: int, feat_dim: int, obs_shape: tuple[int, int, int], *,
                 weight: float = 0.001, lambd: float = 0.01, proj_dim: int = 1000, proj_units: int = 400,
                 proj_layers: int = 1, detach_embed: bool = False, normalize: bool = False,
                 target: str = "posterior", form: str = "report", eps: float = 1e-5,
                 variance_floor: str = "absolute", networks: str = "v1") -> None:
        super().__init__(embed_dim, feat_dim, obs_shape, weight=weight, networks=networks)
        if lambd < 0:
            raise ConfigError(f"Barlow Twins lambd must be >= 0, got {lambd}")
        if form not in ("report", "r2"):
            raise ConfigError(f"objective.form must be 'report' or 'r2', got {form!r}")
        if variance_floor not in FLOORS:
            raise ConfigError(f"objective.variance_floor must be one of {', '.join(FLOORS)}, got {variance_floor!r}")
        if not eps > 0:
            raise ConfigError(f"objective.eps must be positive, got {eps}")
        self.lambd, self.form, self.target = float(lambd), form, check_target(target)
        self.detach_embed, self.normalize = detach_embed, normalize
        self.eps, self.variance_floor = float(eps), variance_floor
        if form == "r2":
            self.proj_dim = embed_dim
            self.embed_proj: nn.Module = nn.Identity()
            self.feat_proj: nn.Module = nn.Linear(feat_dim, embed_dim, bias=False)
        else:
            self.proj_dim = proj_dim
            self.embed_proj = MLP(embed_dim, proj_dim, proj_units, proj_layers)
            self.feat_proj = MLP(feat_dim, proj_dim, proj_units, proj_layers)
        self._last_c: Tensor | None = None

    def loss(self, obs: Tensor, embed: Tensor, post: LatentState,
             prior: LatentState) -> tuple[Tensor, dict[str, Tensor]]:
        """Barlow Twins loss; metrics: objective/on_diag, objective/off_diag."""
        self._check(obs, embed, post, prior)
        feat = (post if self.target == "posterior" else prior).feat  # (B, T, F)
        if self.detach_embed:
            # R2-Dreamer-style: the encoder is shaped by the posterior, not pulled towards the projection.
            embed = embed.detach()
        z_obs = self.embed_proj(embed.flatten(0, 1))  # (N, P)
        z_state = self.feat_proj(feat.flatten(0, 1))  # (N, P)
        # R2-Dreamer standardises with the unbiased std + eps; the report's batch norm with sqrt(var + eps).
        c = cross_correlation(z_obs, z_state, self.eps, self.variance_floor, std_eps=self.form == "r2")  # (P, P)
        loss, on_diag, off_diag = barlow_terms(c, self.lambd)
        if self.normalize:
            loss = loss / self.proj_dim
        if self.record_images:
            self._last_c = c.detach()
        return loss, {"objective/on_diag": on_diag.detach(), "objective/off_diag": off_diag.detach()}

    def images(self) -> dict[str, Tensor]:
        """The first 64 x 64 block of the last recorded C, colour-mapped, with its colour scale (see below)."""
        if self._last_c is None:
            return {}
        return {"image/objective/cross_correlation": correlation_image(self._last_c)}


def correlation_image(c: Tensor, dims: int = 64, zoom: int = 4) -> Tensor:
    """RGB (3, H, W) in [0, 1] of C[:dims, :dims]: blue -1, white 0, red +1 (ideal: a red diagonal on white).

    A colour bar from -1 (bottom) to +1 (top) runs down the right edge. A 1000 x 1000 grey image of the whole
    matrix was ~1.3 MB per log step and looked uniform; this one is a few tens of KB.
    """
    block = c[:dims, :dims].detach().float().clamp(-1, 1).cpu()  # (d, d)
    block = block.repeat_interleave(zoom, 0).repeat_interleave(zoom, 1)  # (H, W)
    bar = torch.linspace(1, -1, block.shape[0])[:, None].expand(-1, 3 * zoom)  # (H, 3 zoom)
    gap = torch.full((block.shape[0], zoom), float("nan"))
    values = torch.cat([block, gap, bar], 1)  # (H, W')
    pos, neg = values.clamp(min=0), (-values).clamp(min=0)
    # White at 0, towards red (1, 0, 0) for positive and blue (0, 0, 1) for negative values.
    rgb = torch.stack([1 - neg, 1 - pos - neg, 1 - pos], 0)  # (3, H, W')
    return torch.nan_to_num(rgb, nan=0.0).clamp(0, 1)
