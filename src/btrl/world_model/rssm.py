"""Dreamer v1 recurrent state-space model: a GRU deterministic path and a Gaussian stochastic state."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from btrl.errors import ConfigError
from btrl.world_model.fast import MaybeCompiled


@dataclass
class RSSMState:
    """Latent state; all tensors share their leading dims (e.g. (B,), (B, T) or (H+1, N))."""

    mean: Tensor  # (..., S)
    std: Tensor  # (..., S)
    stoch: Tensor  # (..., S)
    deter: Tensor  # (..., D)

    def _map(self, fn: Callable[[Tensor], Tensor]) -> RSSMState:
        return RSSMState(*(fn(getattr(self, f.name)) for f in fields(self)))

    @property
    def shape(self) -> torch.Size:
        """Leading (batch) dims."""
        return self.deter.shape[:-1]

    @property
    def feat(self) -> Tensor:
        """deter ⊕ stoch, (..., D + S): what every head reads."""
        return torch.cat([self.deter, self.stoch], -1)

    def detach(self) -> RSSMState:
        """The same state without gradient history."""
        return self._map(Tensor.detach)

    def reshape(self, *shape: int) -> RSSMState:
        """Reshape the leading dims (the feature dim is kept)."""
        return self._map(lambda x: x.reshape(*shape, x.shape[-1]))

    def flatten(self) -> RSSMState:
        """Merge all leading dims into one: (..., X) -> (N, X)."""
        return self.reshape(-1)

    def __getitem__(self, index: int | slice | tuple) -> RSSMState:
        """Index the leading dims of every field, e.g. state[:, t]."""
        return self._map(lambda x: x[index])

    @staticmethod
    def stack(states: Sequence[RSSMState], dim: int = 0) -> RSSMState:
        """Stack states along a new leading dim (dim counts leading dims only, so must be >= 0)."""
        assert dim >= 0, "negative dims would address the feature dim"
        return RSSMState(*(torch.stack([getattr(s, f.name) for s in states], dim) for f in fields(RSSMState)))

    def entropy(self) -> Tensor:
        """Entropy of the Gaussian, summed over the stochastic dims: (...,)."""
        return (0.5 * math.log(2 * math.pi * math.e) + self.std.log()).sum(-1)


def gaussian_kl(post: RSSMState, prior: RSSMState) -> Tensor:
    """KL(post || prior) of diagonal Gaussians, summed over the stochastic dims: (...,)."""
    return gaussian_kl_dims(post, prior).sum(-1)


def gaussian_kl_dims(post: RSSMState, prior: RSSMState) -> Tensor:
    """KL(post || prior) of diagonal Gaussians per stochastic dim: (..., S)."""
    var_ratio = (post.std / prior.std).pow(2)
    mahalanobis = ((post.mean - prior.mean) / prior.std).pow(2)
    return 0.5 * (var_ratio + mahalanobis - 1 - var_ratio.log())


FREE_NATS_MODES = ("batch", "step", "dim")


def free_nats_kl(kl_dims: Tensor, free_nats: float, mode: str = "batch") -> Tensor:
    """The KL term under free nats, from per-dim KLs (..., S); 0 free nats is the plain mean KL in every mode.

    batch: max(mean KL, free_nats), the clamp on the batch mean (Dreamer v1, v2).
    step:  mean of max(KL_t, free_nats), a clamp per time step of each sequence (DreamerV3).
    dim:   Σ_j max(mean KL_j, free_nats / S), free bits per latent dimension (Kingma et al. 2016).
    """
    if mode == "batch":
        return kl_dims.sum(-1).mean().clamp(min=free_nats)
    if mode == "step":
        return kl_dims.sum(-1).clamp(min=free_nats).mean()
    if mode == "dim":
        per_dim = kl_dims.reshape(-1, kl_dims.shape[-1]).mean(0)  # (S,)
        return per_dim.clamp(min=free_nats / kl_dims.shape[-1]).sum()
    raise ConfigError(f"model.free_nats_mode must be one of {', '.join(FREE_NATS_MODES)}, got {mode!r}")


def kl_weights(balance: float | str | None) -> tuple[float, float] | None:
    """(dyn, rep) weights of a KL balance: None (Dreamer v1: one KL, no split), α (DreamerV2: α, 1 - α) or
    'dreamerv3' (1.0, 0.1). dyn pulls the prior towards the (fixed) posterior, rep the posterior towards the
    (fixed) prior."""
    if balance is None:
        return None
    if balance == "dreamerv3":
        return 1.0, 0.1
    if isinstance(balance, str) or not 0 <= balance <= 1:
        raise ConfigError(f"model.kl_balance must be null, a number in [0, 1] or 'dreamerv3', got {balance!r}")
    return float(balance), 1.0 - float(balance)


class RSSM(nn.Module):
    """Dreamer v1 RSSM: img_step is the prior p(s_t | s_{t-1}, a_{t-1}), obs_step adds o_t for the posterior."""

    def __init__(self, action_dim: int, embed_dim: int, deter: int = 200, stoch: int = 30,
                 hidden: int = 200, min_std: float = 0.1) -> None:
        super().__init__()
        for name, value in {"action_dim": action_dim, "embed_dim": embed_dim, "deter": deter, "stoch": stoch,
                                "hidden": hidden}.items():
            if value <= 0:
                raise ConfigError(f"RSSM {name} must be positive, got {value}")
        if min_std < 0:
            raise ConfigError(f"RSSM min_std must be >= 0, got {min_std}")
        self.action_dim, self.embed_dim = action_dim, embed_dim
        self.deter_dim, self.stoch_dim, self.min_std = deter, stoch, min_std
        self.feat_dim = deter + stoch
        # Inputs are concatenations ([stoch, action], [deter, embed]) as in Dreamer v1; observe() applies the
        # action and embed columns of these weights to the whole sequence at once instead of per step.
        self.img_in = nn.Linear(stoch + action_dim, hidden)
        self.cell = nn.GRUCell(hidden, deter)
        self.img_out = nn.Linear(deter, hidden)
        self.prior_head = nn.Linear(hidden, 2 * stoch)
        self.obs_in = nn.Linear(deter + embed_dim, hidden)
        self.post_head = nn.Linear(hidden, 2 * stoch)
        # observe()'s per-step work, on plain tensors so it can be compiled (see compile_steps).
        self._filter = MaybeCompiled(self._filter_step, name="RSSM filter step")

    def compile_steps(self, enabled: bool = True, mode: str | None = None) -> None:
        """torch.compile observe()'s step (one graph, reused for every t); eager after one warning if it fails."""
        self._filter = MaybeCompiled(self._filter_step, enabled, mode, name="RSSM filter step")

    def initial(self, batch_size: int, device: torch.device | None = None,
                dtype: torch.dtype | None = None) -> RSSMState:
        """All-zero state with leading dim (batch_size,)."""
        device = device if device is not None else self.cell.weight_hh.device
        dtype = dtype if dtype is not None else self.cell.weight_hh.dtype
        def zeros(dim: int) -> Tensor:
            return torch.zeros(batch_size, dim, device=device, dtype=dtype)
        return RSSMState(zeros(self.stoch_dim), zeros(self.stoch_dim), zeros(self.stoch_dim), zeros(self.deter_dim))

    def get_feat(self, state: RSSMState) -> Tensor:
        """Features deter ⊕ stoch, (..., F)."""
        return state.feat

    def _gaussian(self, stats: Tensor, deter: Tensor, noise: Tensor | None = None) -> RSSMState:
        """State from (mean, raw std) stats; `noise` (N, S) is the standard-normal draw (drawn here if None)."""
        mean, std = stats.chunk(2, -1)
        std = F.softplus(std) + self.min_std
        noise = torch.randn_like(std) if noise is None else noise
        return RSSMState(mean, std, mean + std * noise, deter)

    def _img_step(self, prev: RSSMState, action_proj: Tensor, noise: Tensor | None = None) -> RSSMState:
        """Prior from prev and the already projected action W_a a (..., hidden)."""
        return self._prior(prev.stoch, prev.deter, action_proj, noise)

    def _prior(self, stoch: Tensor, deter: Tensor, action_proj: Tensor, noise: Tensor | None = None) -> RSSMState:
        """Prior state from the previous stoch (N, S), deter (N, D) and projected action (N, hidden)."""
        w_stoch = self.img_in.weight[:, :self.stoch_dim]
        x = F.elu(F.linear(stoch, w_stoch, self.img_in.bias) + action_proj)  # (N, hidden)
        deter = self.cell(x, deter)  # (N, D)
        return self._gaussian(self.prior_head(F.elu(self.img_out(deter))), deter, noise)

    def _obs_step(self, prev: RSSMState, action_proj: Tensor, embed_proj: Tensor, keep: Tensor | None,
                  noise: tuple[Tensor, Tensor] | tuple[None, None] = (None, None)) -> tuple[RSSMState, RSSMState]:
        """(post, prior) from projected action and embed; keep (N, 1) is 0 where an episode starts.

        noise: the (prior, posterior) standard-normal draws, drawn here (in that order) when None.
        """
        if keep is not None:
            prev = prev._map(lambda x: x * keep)
        prior = self._img_step(prev, action_proj, noise[0])
        w_deter = self.obs_in.weight[:, :self.deter_dim]
        x = F.elu(F.linear(prior.deter, w_deter, self.obs_in.bias) + embed_proj)  # (N, hidden)
        return self._gaussian(self.post_head(x), prior.deter, noise[1]), prior

    def _filter_step(self, stoch: Tensor, deter: Tensor, action_proj: Tensor, embed_proj: Tensor, keep: Tensor,
                     prior_noise: Tensor, post_noise: Tensor) -> tuple[Tensor, ...]:
        """_obs_step on tensors (what torch.compile sees) -> post mean, std, stoch, prior mean, std, stoch, deter."""
        prev = RSSMState(stoch, stoch, stoch, deter)  # mean/std of prev are not read
        post, prior = self._obs_step(prev, action_proj, embed_proj, keep, (prior_noise, post_noise))
        return post.mean, post.std, post.stoch, prior.mean, prior.std, prior.stoch, post.deter

    def _project_action(self, action: Tensor) -> Tensor:
        return F.linear(action, self.img_in.weight[:, self.stoch_dim:])

    def _project_embed(self, embed: Tensor) -> Tensor:
        return F.linear(embed, self.obs_in.weight[:, self.deter_dim:])

    def img_step(self, prev: RSSMState, prev_action: Tensor) -> RSSMState:
        """One prior step: (N, ...) state and (N, A) action -> (N, ...) prior state."""
        assert prev_action.shape[-1] == self.action_dim, prev_action.shape
        return self._img_step(prev, self._project_action(prev_action))

    def obs_step(self, prev: RSSMState, prev_action: Tensor, embed: Tensor,
                 is_first: Tensor | None = None) -> tuple[RSSMState, RSSMState]:
        """One filtering step -> (post, prior); where is_first, prev state and action are zeroed first."""
        assert embed.shape[-1] == self.embed_dim, embed.shape
        assert prev_action.shape[-1] == self.action_dim, prev_action.shape
        keep = None
        if is_first is not None:
            keep = (~is_first.bool()).unsqueeze(-1).to(embed.dtype)  # (N, 1)
            prev_action = prev_action * keep
        return self._obs_step(prev, self._project_action(prev_action), self._project_embed(embed), keep)

    def observe(self, embed: Tensor, action: Tensor, is_first: Tensor, state: RSSMState | None = None,
                sample: bool = True) -> tuple[RSSMState, RSSMState]:
        """Filter a sequence: embed (B, T, E), action (B, T, A), is_first (B, T) -> (post, prior), (B, T, ...).

        sample=False: every stochastic state is its mean (a deterministic filter, what the probes read).
        """
        B, T = embed.shape[:2]
        assert embed.shape == (B, T, self.embed_dim), embed.shape
        assert action.shape == (B, T, self.action_dim), action.shape
        assert is_first.shape == (B, T), is_first.shape
        keep = (~is_first.bool()).unsqueeze(-1).to(embed.dtype)  # (B, T, 1)
        # The action and embed parts of the input layers do not depend on the recurrence: one matmul each.
        action_proj = self._project_action(action * keep)  # (B, T, hidden)
        embed_proj = self._project_embed(embed)  # (B, T, hidden)
        state = state if state is not None else self.initial(B, embed.device, embed.dtype)
        stoch, deter = state.stoch, state.deter
        steps = []
        for t in range(T):
            # Noise is drawn here, outside the (possibly compiled) step, in the order the eager step draws it:
            # compiled and eager filtering then sample the same states.
            # float32 noise, also under bf16 autocast: a bf16 run then samples what the float32 run samples.
            draw = torch.randn_like if sample else torch.zeros_like
            prior_noise = draw(stoch, dtype=torch.float32)
            post_noise = draw(stoch, dtype=torch.float32)
            out = self._filter(stoch, deter, action_proj[:, t], embed_proj[:, t], keep[:, t], prior_noise,
                               post_noise)
            steps.append(out)
            stoch, deter = out[2], out[6]
        # One stack per field at the end: cheaper under autograd than writing into a preallocated buffer,
        # whose every slice assignment would be recorded (and, in backward, copied) separately.
        pm, ps, pz, qm, qs, qz, d = (torch.stack(x, 1) for x in zip(*steps))  # (B, T, ...) each
        return RSSMState(pm, ps, pz, d), RSSMState(qm, qs, qz, d)

    def imagine(self, policy: Callable[[Tensor], Tensor], start: RSSMState,
                horizon: int) -> tuple[RSSMState, Tensor]:
        """Roll the prior forward with policy(feat (N, F)) -> action (N, A).

        Returns states (H+1, N, ...) with index 0 = start, and actions (H, N, A). Gradients flow through the
        dynamics and the policy's samples; detach `start` (and freeze this module) as the caller needs.
        """
        assert len(start.shape) == 1, f"start must have one leading dim (N,), got {tuple(start.shape)}"
        if horizon < 0:
            raise ConfigError(f"imagination horizon must be >= 0, got {horizon}")
        states, actions = [start], []
        state = start
        for _ in range(horizon):
            action = policy(state.feat)  # (N, A)
            assert action.shape == (start.shape[0], self.action_dim), action.shape
            state = self.img_step(state, action)
            states.append(state)
            actions.append(action)
        if actions:
            action_seq = torch.stack(actions, 0)  # (H, N, A)
        else:
            action_seq = start.deter.new_zeros(0, start.shape[0], self.action_dim)
        return RSSMState.stack(states, 0), action_seq

    def kl_loss(self, post: RSSMState, prior: RSSMState, free_nats: float, balance: float | str | None = None,
                mode: str = "batch") -> tuple[Tensor, Tensor]:
        """(KL term, mean KL). Defaults: Dreamer v1's max(mean KL, free_nats), the clamp on the batch mean.

        balance (see `kl_weights`): the term is dyn·free(KL(sg(post) || prior)) + rep·free(KL(post || sg(prior))),
        with the free nats of `mode` (see `free_nats_kl`) applied to each part.
        """
        kl_dims = gaussian_kl_dims(post, prior)  # (B, T, S)
        kl = kl_dims.sum(-1).mean()
        weights = kl_weights(balance)
        if weights is None:
            return free_nats_kl(kl_dims, free_nats, mode), kl
        dyn_w, rep_w = weights
        dyn = free_nats_kl(gaussian_kl_dims(post.detach(), prior), free_nats, mode)
        rep = free_nats_kl(gaussian_kl_dims(post, prior.detach()), free_nats, mode)
        return dyn_w * dyn + rep_w * rep, kl
