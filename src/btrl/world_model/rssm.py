"""The RSSM interface (LatentState, RSSMBase) and Dreamer v1's RSSM: a GRU deterministic path and a Gaussian state."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from btrl.errors import ConfigError
from btrl.world_model.fast import MaybeCompiled


class LatentState:
    """What every latent state is: a dataclass of tensors sharing their leading dims (e.g. (B,), (B, T) or
    (H+1, N)), with a sample `stoch` (..., S) and a deterministic path `deter` (..., D).

    The distribution behind `stoch` is the subclass's (GaussianState: Dreamer v1; CategoricalState: DreamerV3);
    code outside the world model uses only what is defined here.
    """

    stoch: Tensor  # (..., S): the sample, flat
    deter: Tensor  # (..., D)

    def _map(self, fn: Callable[[Tensor], Tensor]) -> LatentState:
        return type(self)(*(fn(getattr(self, f.name)) for f in fields(self)))

    @property
    def shape(self) -> torch.Size:
        """Leading (batch) dims."""
        return self.deter.shape[:-1]

    @property
    def feat(self) -> Tensor:
        """deter ⊕ stoch, (..., D + S): what every head reads."""
        return torch.cat([self.deter, self.stoch], -1)

    def detach(self) -> LatentState:
        """The same state without gradient history."""
        return self._map(Tensor.detach)

    def reshape(self, *shape: int) -> LatentState:
        """Reshape the leading dims (each field keeps its own trailing dims)."""
        lead = len(self.shape)
        return self._map(lambda x: x.reshape(*shape, *x.shape[lead:]))

    def flatten(self) -> LatentState:
        """Merge all leading dims into one: (..., X) -> (N, X)."""
        return self.reshape(-1)

    def __getitem__(self, index: int | slice | tuple) -> LatentState:
        """Index the leading dims of every field, e.g. state[:, t]."""
        return self._map(lambda x: x[index])

    @staticmethod
    def stack(states: Sequence[LatentState], dim: int = 0) -> LatentState:
        """Stack states along a new leading dim (dim counts leading dims only, so must be >= 0)."""
        assert dim >= 0, "negative dims would address the feature dim"
        cls = type(states[0])
        return cls(*(torch.stack([getattr(s, f.name) for s in states], dim) for f in fields(cls)))

    # The distribution's side: each state type implements these.
    def entropy(self) -> Tensor:
        """Entropy of the distribution behind stoch, summed over the stochastic dims: (...,)."""
        raise NotImplementedError

    def kl_dims(self, prior: LatentState) -> Tensor:
        """KL(self || prior) per stochastic variable (a Gaussian dim, a categorical latent): (..., S')."""
        raise NotImplementedError

    def kl(self, prior: LatentState) -> Tensor:
        """KL(self || prior), summed: (...,)."""
        return self.kl_dims(prior).sum(-1)

    def mode(self) -> LatentState:
        """The state with its sample replaced by the distribution's mode (Gaussian: the mean; categorical: one-hot
        of the likeliest class)."""
        raise NotImplementedError

    def expectation(self) -> LatentState:
        """The state with its sample replaced by its expectation (Gaussian: the mean; categorical: the class
        probabilities): what the probes read."""
        raise NotImplementedError


@dataclass
class GaussianState(LatentState):
    """Dreamer v1's state: a diagonal Gaussian over stoch."""

    mean: Tensor  # (..., S)
    std: Tensor  # (..., S)
    stoch: Tensor  # (..., S)
    deter: Tensor  # (..., D)

    def entropy(self) -> Tensor:
        """Entropy of the Gaussian, summed over the stochastic dims: (...,)."""
        return (0.5 * math.log(2 * math.pi * math.e) + self.std.log()).sum(-1)

    def kl_dims(self, prior: LatentState) -> Tensor:
        return gaussian_kl_dims(self, prior)

    def mode(self) -> GaussianState:
        return GaussianState(self.mean, self.std, self.mean, self.deter)

    expectation = mode


# The name the rest of the code has always used for Dreamer v1's state.
RSSMState = GaussianState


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


# Named KL balances: (dyn, rep). 'dreamerv3' is the name btrl first gave to HEAD's split and stays for the runs that
# used it.
KL_BALANCES = {"dreamerv3_2023": (0.5, 0.1), "dreamerv3_head": (1.0, 0.1), "dreamerv3": (1.0, 0.1)}


def kl_weights(balance: float | str | None) -> tuple[float, float] | None:
    """(dyn, rep) weights of a KL balance: None (Dreamer v1: one KL, no split), α (DreamerV2: α, 1 - α), or a
    name of KL_BALANCES: 'dreamerv3_2023' (0.5, 0.1; the 2023 paper), 'dreamerv3_head' (1.0, 0.1; danijar/dreamerv3
    today) and its older name 'dreamerv3'. dyn pulls the prior towards the (fixed) posterior, rep the posterior
    towards the (fixed) prior."""
    if balance is None:
        return None
    if isinstance(balance, str) and balance in KL_BALANCES:
        return KL_BALANCES[balance]
    if isinstance(balance, str) or not 0 <= balance <= 1:
        raise ConfigError(f"model.kl_balance must be null, a number in [0, 1] or one of {', '.join(KL_BALANCES)}, "
                          f"got {balance!r}")
    return float(balance), 1.0 - float(balance)


class RSSMBase(nn.Module):
    """What every RSSM offers the rest of btrl, whatever its latent distribution.

    The filter (observe), the rollouts (img_step, imagine, prior_step) and the KL live here; a subclass
    defines its layers and distribution through initial, noise_like, _prior, _obs_step, _project_action,
    _project_embed and `state_cls`. Behaviours, objectives and probes use only this interface and the
    LatentState one: feat_dim, initial, obs_step, img_step, prior_step + noise_like (the fused imagination step),
    observe, imagine, kl_loss, and a state's feat / entropy / kl / mode / expectation.
    """

    state_cls: type[LatentState]
    action_dim: int
    embed_dim: int
    deter_dim: int
    stoch_dim: int  # size of the flat sample
    feat_dim: int

    def compile_steps(self, enabled: bool = True, mode: str | None = None) -> None:
        """torch.compile observe()'s step (one graph, reused for every t); eager after one warning if it fails."""
        self._filter = MaybeCompiled(self._filter_step, enabled, mode, name="RSSM filter step")

    def get_feat(self, state: LatentState) -> Tensor:
        """Features deter ⊕ stoch, (..., F)."""
        return state.feat

    # -- what a subclass defines
    def initial(self, batch_size: int, device: torch.device | None = None,
                dtype: torch.dtype | None = None) -> LatentState:
        """The state before an episode's first step, leading dim (batch_size,)."""
        raise NotImplementedError

    def noise_like(self, stoch: Tensor, sample: bool = True) -> Tensor:
        """The standard draw behind one step's sample for states with sample `stoch` (N, S), float32; zeros
        (sample=False) make the step take the mode. Drawn outside compiled steps, in a fixed order."""
        raise NotImplementedError

    def _prior(self, stoch: Tensor, deter: Tensor, action_proj: Tensor, noise: Tensor | None = None) -> LatentState:
        """Prior state from the previous stoch (N, S), deter (N, D) and projected action (N, hidden)."""
        raise NotImplementedError

    def _obs_step(self, prev: LatentState, action_proj: Tensor, embed_proj: Tensor, keep: Tensor | None,
                  noise: tuple[Tensor, Tensor] | tuple[None, None] = (None, None), start: LatentState | None = None
                  ) -> tuple[LatentState, LatentState]:
        """(post, prior) from projected action and embed; keep (N, 1) is 0 where an episode starts, which then
        starts from `start` (leading dim 1 or N; `initial`'s when None)."""
        raise NotImplementedError

    def _project_action(self, action: Tensor) -> Tensor:
        raise NotImplementedError

    def _project_embed(self, embed: Tensor) -> Tensor:
        raise NotImplementedError

    # -- the interface
    def prior_step(self, stoch: Tensor, deter: Tensor, action: Tensor, noise: Tensor) -> LatentState:
        """One prior step on plain tensors, what a behaviour's (compiled) imagination step calls: previous stoch
        (N, S), deter (N, D), action (N, A) and the draw `noise_like(stoch)` -> the next prior state."""
        return self._prior(stoch, deter, self._project_action(action), noise)

    def _filter_step(self, stoch: Tensor, deter: Tensor, action_proj: Tensor, embed_proj: Tensor, keep: Tensor,
                     prior_noise: Tensor, post_noise: Tensor, start_stoch: Tensor, start_deter: Tensor
                     ) -> tuple[Tensor, ...]:
        """_obs_step on tensors (what torch.compile sees) -> the posterior's fields, then the prior's but deter.

        start_stoch (1, S), start_deter (1, D): the initial state, computed once per sequence by observe().
        """
        prev, start = self._state_from(stoch, deter), self._state_from(start_stoch, start_deter)
        post, prior = self._obs_step(prev, action_proj, embed_proj, keep, (prior_noise, post_noise), start)
        return (*(getattr(post, f.name) for f in fields(post)),
                *(getattr(prior, f.name) for f in fields(prior) if f.name != "deter"))

    def _state_from(self, stoch: Tensor, deter: Tensor) -> LatentState:
        """A state holding only a sample and a deter (the rest is not read by the next step)."""
        names = [f.name for f in fields(self.state_cls)]
        return self.state_cls(*(deter if n == "deter" else stoch for n in names))

    def img_step(self, prev: LatentState, prev_action: Tensor) -> LatentState:
        """One prior step: (N, ...) state and (N, A) action -> (N, ...) prior state."""
        assert prev_action.shape[-1] == self.action_dim, prev_action.shape
        return self._prior(prev.stoch, prev.deter, self._project_action(prev_action),
                           self.noise_like(prev.stoch))

    def obs_step(self, prev: LatentState, prev_action: Tensor, embed: Tensor,
                 is_first: Tensor | None = None) -> tuple[LatentState, LatentState]:
        """One filtering step -> (post, prior); where is_first, the episode starts again from `initial`."""
        assert embed.shape[-1] == self.embed_dim, embed.shape
        assert prev_action.shape[-1] == self.action_dim, prev_action.shape
        keep = None
        if is_first is not None:
            keep = (~is_first.bool()).unsqueeze(-1).to(embed.dtype)  # (N, 1)
            prev_action = prev_action * keep
        noise = (self.noise_like(prev.stoch), self.noise_like(prev.stoch))
        return self._obs_step(prev, self._project_action(prev_action), self._project_embed(embed), keep, noise)

    def observe(self, embed: Tensor, action: Tensor, is_first: Tensor, state: LatentState | None = None,
                sample: bool = True) -> tuple[LatentState, LatentState]:
        """Filter a sequence: embed (B, T, E), action (B, T, A), is_first (B, T) -> (post, prior), (B, T, ...).

        sample=False: every stochastic state is its mode (a deterministic filter, what the probes read).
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
        start = self.initial(1, embed.device, embed.dtype)  # what is_first resets to: once, not every step
        names = [f.name for f in fields(self.state_cls)]
        n, i_stoch, i_deter = len(names), names.index("stoch"), names.index("deter")
        steps = []
        for t in range(T):
            # Noise is drawn here, outside the (possibly compiled) step, in the order the eager step draws it:
            # compiled and eager filtering then sample the same states.
            # float32 noise, also under bf16 autocast: a bf16 run then samples what the float32 run samples.
            prior_noise = self.noise_like(stoch, sample)
            post_noise = self.noise_like(stoch, sample)
            out = self._filter(stoch, deter, action_proj[:, t], embed_proj[:, t], keep[:, t], prior_noise,
                               post_noise, start.stoch, start.deter)
            steps.append(out)
            stoch, deter = out[i_stoch], out[i_deter]
        # One stack per field at the end: cheaper under autograd than writing into a preallocated buffer,
        # whose every slice assignment would be recorded (and, in backward, copied) separately.
        stacked = [torch.stack(x, 1) for x in zip(*steps)]  # (B, T, ...) each
        post = self.state_cls(*stacked[:n])
        prior_fields = iter(stacked[n:])
        prior = self.state_cls(*(stacked[i_deter] if name == "deter" else next(prior_fields) for name in names))
        return post, prior

    def imagine(self, policy: Callable[[Tensor], Tensor], start: LatentState,
                horizon: int) -> tuple[LatentState, Tensor]:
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
        return LatentState.stack(states, 0), action_seq

    def kl_loss(self, post: LatentState, prior: LatentState, free_nats: float, balance: float | str | None = None,
                mode: str = "batch") -> tuple[Tensor, Tensor]:
        """(KL term, mean KL). Defaults: Dreamer v1's max(mean KL, free_nats), the clamp on the batch mean.

        balance (see `kl_weights`): the term is dyn·free(KL(sg(post) || prior)) + rep·free(KL(post || sg(prior))),
        with the free nats of `mode` (see `free_nats_kl`) applied to each part.
        """
        weights = kl_weights(balance)
        if weights is None:
            kl_dims = post.kl_dims(prior)  # (B, T, S')
            return free_nats_kl(kl_dims, free_nats, mode), kl_dims.sum(-1).mean()
        dyn_w, rep_w = weights
        dyn_dims = post.detach().kl_dims(prior)  # (B, T, S'): the same values as KL(post || prior)
        kl = dyn_dims.detach().sum(-1).mean()
        dyn = free_nats_kl(dyn_dims, free_nats, mode)
        rep = free_nats_kl(post.kl_dims(prior.detach()), free_nats, mode)
        return dyn_w * dyn + rep_w * rep, kl


class RSSM(RSSMBase):
    """Dreamer v1 RSSM: img_step is the prior p(s_t | s_{t-1}, a_{t-1}), obs_step adds o_t for the posterior."""

    state_cls = GaussianState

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

    def initial(self, batch_size: int, device: torch.device | None = None,
                dtype: torch.dtype | None = None) -> GaussianState:
        """All-zero state with leading dim (batch_size,)."""
        device = device if device is not None else self.cell.weight_hh.device
        dtype = dtype if dtype is not None else self.cell.weight_hh.dtype
        def zeros(dim: int) -> Tensor:
            return torch.zeros(batch_size, dim, device=device, dtype=dtype)
        return GaussianState(zeros(self.stoch_dim), zeros(self.stoch_dim), zeros(self.stoch_dim),
                             zeros(self.deter_dim))

    def noise_like(self, stoch: Tensor, sample: bool = True) -> Tensor:
        """Standard-normal draws (N, S)."""
        return (torch.randn_like if sample else torch.zeros_like)(stoch, dtype=torch.float32)

    def _gaussian(self, stats: Tensor, deter: Tensor, noise: Tensor | None = None) -> GaussianState:
        """State from (mean, raw std) stats; `noise` (N, S) is the standard-normal draw (drawn here if None)."""
        mean, std = stats.chunk(2, -1)
        std = F.softplus(std) + self.min_std
        noise = torch.randn_like(std) if noise is None else noise
        return GaussianState(mean, std, mean + std * noise, deter)

    def _img_step(self, prev: GaussianState, action_proj: Tensor, noise: Tensor | None = None) -> GaussianState:
        """Prior from prev and the already projected action W_a a (..., hidden)."""
        return self._prior(prev.stoch, prev.deter, action_proj, noise)

    def _prior(self, stoch: Tensor, deter: Tensor, action_proj: Tensor, noise: Tensor | None = None) -> GaussianState:
        w_stoch = self.img_in.weight[:, :self.stoch_dim]
        x = F.elu(F.linear(stoch, w_stoch, self.img_in.bias) + action_proj)  # (N, hidden)
        deter = self.cell(x, deter)  # (N, D)
        return self._gaussian(self.prior_head(F.elu(self.img_out(deter))), deter, noise)

    def _obs_step(self, prev: GaussianState, action_proj: Tensor, embed_proj: Tensor, keep: Tensor | None,
                  noise: tuple[Tensor, Tensor] | tuple[None, None] = (None, None), start: LatentState | None = None
                  ) -> tuple[GaussianState, GaussianState]:
        """(post, prior) from projected action and embed; keep (N, 1) is 0 where an episode starts (the state
        starts again from zeros, `initial`'s, so `start` is not read).

        noise: the (prior, posterior) standard-normal draws, drawn here (in that order) when None.
        """
        if keep is not None:
            prev = prev._map(lambda x: x * keep)
        prior = self._img_step(prev, action_proj, noise[0])
        w_deter = self.obs_in.weight[:, :self.deter_dim]
        x = F.elu(F.linear(prior.deter, w_deter, self.obs_in.bias) + embed_proj)  # (N, hidden)
        return self._gaussian(self.post_head(x), prior.deter, noise[1]), prior

    def _project_action(self, action: Tensor) -> Tensor:
        return F.linear(action, self.img_in.weight[:, self.stoch_dim:])

    def _project_embed(self, embed: Tensor) -> Tensor:
        return F.linear(embed, self.obs_in.weight[:, self.deter_dim:])
