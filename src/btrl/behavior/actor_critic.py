"""Dreamer v1 actor-critic, learned from rollouts imagined by the world model.

The actor is trained by backpropagating λ-returns through the (frozen) learned dynamics; the critic
regresses the detached λ-returns. Gradients of either loss reach only its own network: the world model
and the critic are frozen while the actor's rollout is built, which is the mistake several ports make.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.distributions import Independent, Normal, TanhTransform, TransformedDistribution

from btrl.errors import ConfigError
from btrl.networks import keras_init_
from btrl.world_model.fast import MaybeCompiled
from btrl.world_model.rssm import LatentState


def lambda_return(reward: Tensor, value: Tensor, discount: Tensor, bootstrap: Tensor,
                  lambda_: float, unrolled: bool | None = None) -> Tensor:
    """λ-returns G_t = r_t + γ_t ((1 − λ) v_t + λ G_{t+1}), with G_H = bootstrap.

    reward, value, discount: (H, N), where index t describes the transition *into* state t+1:
    reward[t] = r(s_{t+1}), value[t] = v(s_{t+1}), discount[t] = γ. bootstrap: (N,), usually v(s_H).
    unrolled: the recursion as a dozen whole-horizon ops instead of ~3H per-step ones; None: on any device but
    a CPU, where a kernel launch costs more than the H-fold arithmetic (measured on a CPU, the loop is as fast
    at experiment=cpu sizes and 4x faster at 50 x 50).
    Returns (H, N): the target for the state each step starts from.
    """
    assert reward.shape == value.shape == discount.shape, (reward.shape, value.shape, discount.shape)
    assert bootstrap.shape == reward.shape[1:], (bootstrap.shape, reward.shape)
    # At least float32, also from bf16 inputs under autocast: a bf16 sum over the horizon loses the small
    # terms, and a bf16 γ = 0.99 is 0.98828125 (an 85-step horizon instead of 100). float64 stays float64.
    dtype = torch.promote_types(torch.promote_types(reward.dtype, value.dtype),
                                torch.promote_types(discount.dtype, torch.float32))
    reward, value, discount, bootstrap = (x.to(dtype) for x in (reward, value, discount, bootstrap))
    # The (1 − λ) part does not depend on later returns, so compute it for all steps at once.
    inputs = reward + discount * (1.0 - lambda_) * value  # (H, N)
    if unrolled if unrolled is not None else reward.device.type != "cpu":
        return _unrolled_recursion(inputs, discount * lambda_, bootstrap)
    returns = []
    last = bootstrap
    for t in reversed(range(reward.shape[0])):
        last = inputs[t] + discount[t] * lambda_ * last
        returns.append(last)
    return torch.stack(returns[::-1])


def _unrolled_recursion(inputs: Tensor, c: Tensor, bootstrap: Tensor) -> Tensor:
    """G_t = x_t + c_t G_{t+1}, G_H = bootstrap, as G_t = Σ_{k≥t} (Π_{t≤j<k} c_j) x_k + (Π_{j≥t} c_j) G_H.

    inputs x, c: (H, N); bootstrap (N,). Products by cumprod, not division, so a zero c (λ = 0, a terminal
    discount) is exact.
    """
    horizon = inputs.shape[0]
    lower = torch.ones(horizon, horizon, dtype=torch.bool, device=c.device).tril()[..., None]  # (j, t, 1): j ≥ t
    one = torch.ones((), dtype=c.dtype, device=c.device)
    prods = torch.where(lower, c[:, None], one).cumprod(0)  # (j, t, N): Π_{t≤i≤j} c_i, 1 for j < t
    weights = torch.cat([torch.ones_like(prods[:1]), prods[:-1]], 0) * lower  # (k, t, N): x_k's weight in G_t
    return (weights * inputs[:, None]).sum(0) + prods[-1] * bootstrap  # (H, N)


@contextlib.contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Temporarily stop gradients into the parameters of `modules` (inputs still get gradients)."""
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def mlp(in_dim: int, out_dim: int, units: int, layers: int) -> nn.Sequential:
    """`layers` ELU hidden layers of `units`, then a linear output."""
    blocks: list[nn.Module] = []
    for i in range(layers):
        blocks += [nn.Linear(in_dim if i == 0 else units, units), nn.ELU()]
    blocks.append(nn.Linear(units if layers else in_dim, out_dim))
    return nn.Sequential(*blocks)


class Actor(nn.Module):
    """Tanh-transformed Normal policy over [-1, 1]^A (Dreamer v1)."""

    def __init__(self, feat_dim: int, action_dim: int, units: int = 400, layers: int = 4,
                 init_std: float = 5.0, min_std: float = 1e-4, mean_scale: float = 5.0):
        super().__init__()
        self.net = mlp(feat_dim, 2 * action_dim, units, layers)
        # softplus(raw + shift) = init_std at raw = 0, so the policy starts broad.
        self.std_shift = math.log(math.expm1(init_std))
        self.min_std = min_std
        self.mean_scale = mean_scale

    def _mean_std(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw_std = self.net(feat).chunk(2, dim=-1)
        # Bounded mean keeps tanh out of saturation early in training.
        mean = self.mean_scale * torch.tanh(mean / self.mean_scale)
        return mean, F.softplus(raw_std + self.std_shift) + self.min_std

    def forward(self, feat: Tensor) -> Independent:
        """Action distribution for feat (..., F); samples are (..., A)."""
        mean, std = self._mean_std(feat)
        dist = TransformedDistribution(Normal(mean, std), [TanhTransform(cache_size=1)])
        return Independent(dist, 1)

    def rsample(self, feat: Tensor, noise: Tensor) -> Tensor:
        """`forward(feat).rsample()` given its standard-normal draw `noise` (..., A), without the distribution.

        The same arithmetic (tanh(mean + noise·std)); it skips the distribution objects, whose argument
        validation costs a host sync per call, and it can be compiled.
        """
        mean, std = self._mean_std(feat)
        return torch.tanh(mean + noise * std)

    def sample_entropy(self, feat: Tensor, noise: Tensor) -> Tensor:
        """One-sample estimate −log π(a|s) (...,) of the policy's entropy at the action drawn with `noise` (..., A).

        Entropy of a tanh-Normal has no closed form; −log π of a sample is unbiased. Its log|det| part,
        −log(1 − tanh²(x)), grows without bound as tanh saturates: its gradient in the pre-tanh sample x,
        −2·tanh(x), does not vanish where the return's does (the bounded mean's own tanh still can).
        """
        mean, std = self._mean_std(feat)
        pre_tanh = mean + noise * std  # (..., A)
        # log(1 − tanh²(x)) = 2 (log 2 − x − softplus(−2x)), stable for large |x|.
        log_det = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
        log_prob = -0.5 * noise.pow(2) - std.log() - 0.5 * math.log(2 * math.pi) - log_det
        return -log_prob.sum(-1)

    def mode(self, feat: Tensor) -> Tensor:
        """The deterministic action used for evaluation: tanh of the Normal's mean."""
        mean, _ = self.net(feat).chunk(2, dim=-1)
        return torch.tanh(self.mean_scale * torch.tanh(mean / self.mean_scale))


class Critic(nn.Module):
    """State-value MLP v(s) on the world model's feature."""

    def __init__(self, feat_dim: int, units: int = 400, layers: int = 3):
        super().__init__()
        self.net = mlp(feat_dim, 1, units, layers)

    def forward(self, feat: Tensor) -> Tensor:
        """Value of feat (..., F) -> (...)."""
        return self.net(feat).squeeze(-1)


def exploring_action(actor: nn.Module, feat: Tensor, action_dim: int, noise: float,
                     draws: Tensor | None = None) -> Tensor:
    """actor.rsample(feat, ε₁) + noise·ε₂ clamped to [-1, 1], from standard-normal draws (N, 2A) = [ε₁, ε₂].

    Both behaviours explore so; draws come from the Collector (coloured noise, btrl.noise) or, when None, fresh
    white ones.
    """
    if draws is None:
        draws = torch.randn(*feat.shape[:-1], 2 * action_dim, device=feat.device)
    sample_draw, noise_draw = draws.chunk(2, dim=-1)  # (N, A) each
    return (actor.rsample(feat, sample_draw) + noise * noise_draw).clamp(-1.0, 1.0)


class ActorCritic(nn.Module):
    """Learns behaviour from imagined rollouts of `horizon` steps from every posterior state."""

    def __init__(self, feat_dim: int, action_dim: int, horizon: int = 15, gamma: float = 0.99,
                 lambda_: float = 0.95, actor_units: int = 400, actor_layers: int = 4,
                 critic_units: int = 400, critic_layers: int = 3, init_std: float = 5.0,
                 min_std: float = 1e-4, mean_scale: float = 5.0, actor_entropy: float = 0.0,
                 init: str = "keras", compile: bool = False):
        super().__init__()
        if init not in ("keras", "torch"):
            raise ConfigError(f"behavior.init must be 'keras' or 'torch', got {init!r}")
        if horizon < 1:
            raise ConfigError(f"behavior.horizon must be a positive integer, got {horizon}")
        if not 0.0 <= gamma <= 1.0 or not 0.0 <= lambda_ <= 1.0:
            raise ConfigError(f"behavior.gamma and behavior.lambda_ must lie in [0, 1], got {gamma}, {lambda_}")
        if actor_entropy < 0:
            raise ConfigError(f"behavior.actor_entropy must be >= 0, got {actor_entropy}")
        self.horizon, self.gamma, self.lambda_ = horizon, gamma, lambda_
        # 0 is Dreamer v1. A small bonus (DreamerV2 uses one) counters the tanh policy's drift into a
        # saturated constant action, where the return's gradient vanishes (see sample_entropy). On its own it
        # did not lift experiment=cpu off cartpole's constant-action plateau (README, learn check).
        self.actor_entropy = actor_entropy
        self.actor = Actor(feat_dim, action_dim, actor_units, actor_layers, init_std, min_std, mean_scale)
        self.critic = Critic(feat_dim, critic_units, critic_layers)
        if init == "keras":
            # Dreamer v1 initialises every layer as Keras does (Glorot-uniform, zero biases); PyTorch's default
            # left the actor's mean varying ~10x less over states at init. init='torch' keeps PyTorch's.
            self.actor.apply(keras_init_)
            self.critic.apply(keras_init_)
        self.action_dim = action_dim
        self.compile_steps(compile)

    def compile_steps(self, enabled: bool = True, mode: str | None = None) -> None:
        """torch.compile the imagination step (actor + prior, one graph); eager after one warning if it fails."""
        self._step = MaybeCompiled(self._imagine_step, enabled, mode, name="imagination step")

    def _imagine_step(self, rssm: nn.Module, feat: Tensor, stoch: Tensor, deter: Tensor, action_noise: Tensor,
                      state_noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One imagined step from feat (N, F) = deter ⊕ stoch -> next (feat, stoch, deter)."""
        action = self.actor.rsample(feat, action_noise)  # (N, A)
        prior = rssm.prior_step(stoch, deter, action, state_noise)
        return prior.feat, prior.stoch, prior.deter

    def imagine(self, rssm: nn.Module, start: LatentState) -> tuple[Tensor, Tensor]:
        """A rollout from start (N, ...): rssm.imagine with this actor, fused per step.

        Returns features (H+1, N, F) and the standard-normal draws (H, N, A) behind the actions taken from
        feat[:-1].
        """
        feat, stoch, deter = start.feat, start.stoch, start.deter
        feats, noises = [feat], []
        for _ in range(self.horizon):
            # Drawn outside the (possibly compiled) step, in the order actor(f).rsample() and img_step draw.
            # float32 also under bf16 autocast, so a bf16 run samples what a float32 run samples.
            action_noise = torch.randn(*stoch.shape[:-1], self.action_dim, device=feat.device)
            state_noise = rssm.noise_like(stoch)
            feat, stoch, deter = self._step(rssm, feat, stoch, deter, action_noise, state_noise)
            feats.append(feat)
            noises.append(action_noise)
        return torch.stack(feats, 0), torch.stack(noises, 0)

    def loss(self, world_model: nn.Module, start: "LatentState", replay_reward: Tensor | None = None
             ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Actor and critic losses from rollouts that start at `start` (any leading dims, detached here).

        replay_reward: the behaviours' shared signature; Dreamer v1 learns only in imagination and ignores it.
        """
        start = start.detach().reshape(-1)  # (N, ...) with N = B·T
        with frozen(world_model, self.critic):
            # Actions are reparameterised samples, so the return's gradient reaches the actor through the
            # frozen dynamics, reward head and critic.
            feat, action_noise = self.imagine(world_model.rssm, start)  # (H+1, N, F), (H, N, A)
            # float32 also under bf16 autocast, where the heads' last Linear outputs bf16: the discount, the
            # returns, the weights and the critic's target are built from these.
            reward = world_model.reward(feat[1:]).float()  # (H, N)
            value = self.critic(feat[1:]).float()  # (H, N)
        discount = torch.full_like(reward, self.gamma, dtype=torch.float32)  # (H, N)
        returns = lambda_return(reward, value, discount, value[-1], self.lambda_)  # (H, N), float32
        # Later steps of a rollout count less, as they would in the real discounted return.
        weight = torch.cumprod(torch.cat([torch.ones_like(discount[:1]), discount[:-1]]), 0).detach()  # (H, N)
        actor_loss = -(weight * returns).mean()
        metrics = {}
        if self.actor_entropy > 0:
            # The policy at each imagined state, with the rollout's own draws; states detached so the bonus
            # shapes only the action distribution there, not the path that led to it (as DreamerV2 does).
            entropy = self.actor.sample_entropy(feat[:-1].detach(), action_noise)  # (H, N)
            actor_loss = actor_loss - self.actor_entropy * (weight * entropy).mean()
            metrics["actor/entropy"] = entropy.detach().mean()
        # (H, N): v(s_t) for the state each return starts from, float32 as its target is
        value_pred = self.critic(feat[:-1].detach()).float()
        critic_loss = 0.5 * (weight * (value_pred - returns.detach()) ** 2).mean()
        with torch.no_grad():
            # Share of start states whose eval action is pinned at the bound: near 1 is the constant-action
            # plateau where the tanh's slope, and so the return's gradient, has all but vanished.
            metrics["actor/mode_saturated"] = (self.actor.mode(start.feat).abs() > 0.99).float().mean()
        metrics.update({
            "actor/imagined_return": returns.detach().mean(),
            "actor/imagined_reward": reward.detach().mean(),
            "critic/value": value_pred.detach().mean(),
        })
        return actor_loss, critic_loss, metrics

    @torch.no_grad()
    def act(self, feat: Tensor, explore: bool, noise: float, draws: Tensor | None = None) -> Tensor:
        """Action for feat (N, F): a sample plus Gaussian exploration noise, or the mode when evaluating."""
        if not explore:
            return self.actor.mode(feat)
        return exploring_action(self.actor, feat, self.action_dim, noise, draws)
