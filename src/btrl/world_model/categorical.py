"""DreamerV3's RSSM (Hafner et al. 2023): categorical latents with straight-through samples and a 1% uniform mix,
a LayerNorm GRU, normalised SiLU layers and a learned initial state."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from btrl.errors import ConfigError
from btrl.networks import LayerNormGRUCell
from btrl.world_model.fast import MaybeCompiled
from btrl.world_model.rssm import LatentState, RSSMBase


@dataclass
class CategoricalState(LatentState):
    """`latents` categorical variables of `classes` classes each; stoch is their one-hot sample, flat."""

    logits: Tensor  # (..., latents, classes): log-probabilities, the uniform mix included
    stoch: Tensor  # (..., latents · classes)
    deter: Tensor  # (..., D)

    @property
    def probs(self) -> Tensor:
        """Class probabilities (..., latents, classes), float32."""
        return self.logits.float().softmax(-1)

    def entropy(self) -> Tensor:
        """Entropy summed over the latents: (...,)."""
        log_p = self.logits.float().log_softmax(-1)
        return -(log_p.exp() * log_p).sum((-2, -1))

    def kl_dims(self, prior: LatentState) -> Tensor:
        """KL(self || prior) per latent, summed over its classes: (..., latents)."""
        assert isinstance(prior, CategoricalState), type(prior)
        log_q, log_p = self.logits.float().log_softmax(-1), prior.logits.float().log_softmax(-1)
        return (log_q.exp() * (log_q - log_p)).sum(-1)

    def mode(self) -> CategoricalState:
        one_hot = _one_hot(self.logits.argmax(-1), self.logits).to(self.stoch.dtype)
        return CategoricalState(self.logits, one_hot.flatten(-2), self.deter)

    def expectation(self) -> CategoricalState:
        return CategoricalState(self.logits, self.probs.to(self.stoch.dtype).flatten(-2), self.deter)


def _one_hot(index: Tensor, like: Tensor) -> Tensor:
    """One-hot (..., C), float32, of index (...) with like's class count: a scatter, which never reads the index
    on the host (F.one_hot checks its range there, a host sync per call that `make gpu-check` counts)."""
    return torch.zeros_like(like, dtype=torch.float32).scatter_(-1, index.unsqueeze(-1), 1.0)


def straight_through_sample(logits: Tensor, gumbel: Tensor) -> Tensor:
    """One-hot sample (..., classes) of argmax(logits + gumbel) whose gradient is that of the probabilities.

    The forward value is exactly one-hot; d(sample)/d(logits) = d(softmax(logits))/d(logits).
    """
    probs = logits.float().softmax(-1)
    one_hot = _one_hot((logits.float() + gumbel).argmax(-1), logits)
    return one_hot + (probs - probs.detach())  # the bracket is exactly 0: the value stays exactly one-hot


def unimix_logits(raw: Tensor, unimix: float) -> Tensor:
    """log((1 - unimix) softmax(raw) + unimix / classes), float32: every class keeps at least unimix / classes."""
    if unimix == 0:  # the raw log-probabilities: log(softmax) would underflow to -inf, and 0 · -inf is nan
        return raw.float().log_softmax(-1)
    probs = (1 - unimix) * raw.float().softmax(-1) + unimix / raw.shape[-1]
    return probs.log()


class CategoricalRSSM(RSSMBase):
    """DreamerV3's RSSM. The prior's input is [stoch, action] -> Linear -> LayerNorm -> SiLU into a LayerNorm GRU;
    prior and posterior logits each come from one normalised SiLU layer (on deter, and on [deter, embed])."""

    state_cls = CategoricalState

    def __init__(self, action_dim: int, embed_dim: int, deter: int = 512, stoch: int = 32, classes: int = 32,
                 hidden: int = 512, unimix: float = 0.01, learned_init: bool = True) -> None:
        super().__init__()
        for name, value in {"action_dim": action_dim, "embed_dim": embed_dim, "deter": deter, "stoch": stoch,
                            "classes": classes, "hidden": hidden}.items():
            if not isinstance(value, int) or value <= 0:
                raise ConfigError(f"RSSM {name} must be a positive integer, got {value!r}")
        if classes < 2:
            raise ConfigError(f"model.classes must be at least 2, got {classes}")
        if not 0 <= unimix < 1:
            raise ConfigError(f"model.unimix must lie in [0, 1), got {unimix}")
        self.action_dim, self.embed_dim, self.deter_dim = action_dim, embed_dim, deter
        self.latents, self.classes, self.unimix = stoch, classes, float(unimix)
        self.stoch_dim = stoch * classes
        self.feat_dim = deter + self.stoch_dim
        # Bias-free linear layers before a LayerNorm, as DreamerV3's (the norm's own shift stands in for it).
        self.img_in = nn.Linear(self.stoch_dim + action_dim, hidden, bias=False)
        self.img_in_norm = nn.LayerNorm(hidden)
        self.cell = LayerNormGRUCell(hidden, deter)
        self.img_out = nn.Sequential(nn.Linear(deter, hidden, bias=False), nn.LayerNorm(hidden), nn.SiLU())
        self.prior_head = nn.Linear(hidden, self.stoch_dim)
        self.obs_in = nn.Linear(deter + embed_dim, hidden, bias=False)
        self.obs_in_norm = nn.LayerNorm(hidden)
        self.post_head = nn.Linear(hidden, self.stoch_dim)
        # deter_0 = tanh(W) (2023 `initial: learned`); learned_init=False keeps W = 0: deter_0 = 0, and stoch_0 is
        # still the prior's mode there.
        self.init_deter = nn.Parameter(torch.zeros(deter), requires_grad=learned_init)
        self._filter = MaybeCompiled(self._filter_step, name="RSSM filter step")

    def _logits(self, raw: Tensor) -> Tensor:
        return unimix_logits(raw.unflatten(-1, (self.latents, self.classes)), self.unimix)  # (N, L, C)

    def _state(self, raw: Tensor, deter: Tensor, noise: Tensor | None) -> CategoricalState:
        logits = self._logits(raw)
        noise = self.noise_like(deter.new_zeros(*deter.shape[:-1], self.stoch_dim)) if noise is None else noise
        stoch = straight_through_sample(logits, noise).flatten(-2).to(deter.dtype)  # (N, L·C)
        return CategoricalState(logits, stoch, deter)

    def initial(self, batch_size: int, device: torch.device | None = None,
                dtype: torch.dtype | None = None) -> CategoricalState:
        """The learned start: deter = tanh(init_deter), stoch = the mode of the prior there; (batch_size, ...)."""
        device = device if device is not None else self.init_deter.device
        # contiguous: a stride-0 view would make a compiled filter step compile a second graph for it.
        deter = torch.tanh(self.init_deter).to(device).expand(batch_size, self.deter_dim).contiguous()
        if dtype is not None:
            deter = deter.to(dtype)
        logits = self._logits(self.prior_head(self.img_out(deter)))  # (N, L, C)
        stoch = deter.new_zeros(batch_size, self.stoch_dim)  # replaced by the mode
        return CategoricalState(logits, stoch, deter).mode()

    def noise_like(self, stoch: Tensor, sample: bool = True) -> Tensor:
        """Gumbel draws (N, latents, classes): argmax(logits + draw) samples the class; zeros give the mode."""
        shape = (*stoch.shape[:-1], self.latents, self.classes)
        if not sample:
            return torch.zeros(shape, device=stoch.device, dtype=torch.float32)
        uniform = torch.rand(shape, device=stoch.device, dtype=torch.float32)
        return -torch.log(-torch.log(uniform.clamp(1e-20, 1 - 1e-7)))

    def _prior(self, stoch: Tensor, deter: Tensor, action_proj: Tensor,
               noise: Tensor | None = None) -> CategoricalState:
        x = F.linear(stoch, self.img_in.weight[:, :self.stoch_dim]) + action_proj  # (N, hidden)
        x = F.silu(self.img_in_norm(x))
        deter = self.cell(x, deter)  # (N, D)
        return self._state(self.prior_head(self.img_out(deter)), deter, noise)

    def _obs_step(self, prev: CategoricalState, action_proj: Tensor, embed_proj: Tensor, keep: Tensor | None,
                  noise: tuple[Tensor, Tensor] | tuple[None, None] = (None, None),
                  start: LatentState | None = None) -> tuple[CategoricalState, CategoricalState]:
        """(post, prior); where keep (N, 1) is 0 an episode starts again from the learned initial state `start`
        (leading dim 1 or N; computed here when None)."""
        stoch, deter = prev.stoch, prev.deter
        if keep is not None:
            start = start if start is not None else self.initial(deter.shape[0], deter.device, deter.dtype)
            stoch = keep * stoch + (1 - keep) * start.stoch
            deter = keep * deter + (1 - keep) * start.deter
        prior = self._prior(stoch, deter, action_proj, noise[0])
        x = F.linear(prior.deter, self.obs_in.weight[:, :self.deter_dim]) + embed_proj  # (N, hidden)
        return self._state(self.post_head(F.silu(self.obs_in_norm(x))), prior.deter, noise[1]), prior

    def _project_action(self, action: Tensor) -> Tensor:
        return F.linear(action, self.img_in.weight[:, self.stoch_dim:])

    def _project_embed(self, embed: Tensor) -> Tensor:
        return F.linear(embed, self.obs_in.weight[:, self.deter_dim:])
