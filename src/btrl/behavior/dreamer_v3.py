"""DreamerV3's behaviour learner (Hafner et al. 2023), for continuous actions, behind Dreamer v1's interface.

What it changes against `actor_critic.py` (Dreamer v1), each piece with its source in danijar/dreamerv3 —
"2023" is the paper's code release (commit 8fa35f8, `dreamerv3/agent.py` ImagActorCritic/VFunction,
`jaxutils.py`, `nets.py`), "HEAD" the current one (`dreamerv3/agent.py` imag_loss, `embodied/jax/`):

- Returns are divided by a running 5th-95th percentile range with a floor of 1 (2023 `jaxutils.Moments`
  perc_ema; HEAD `utils.Normalize` perc), so a fixed entropy weight of 3e-4 means the same on every task.
- The actor is a Normal with mean tanh(x) and std in [0.1, 1] (2023 `nets.MLP` dist=normal; HEAD
  bounded_normal); its noise is added after the squashing, so a mean at the bound still explores. Actions
  enter the dynamics scaled into [-1, 1] (2023 RSSM action_clip; HEAD `rssm.py`).
- The actor's gradient is REINFORCE with the critic as baseline (HEAD, for every action space) or
  backpropagation through the frozen dynamics (2023 `actor_grad_cont: backprop`): `actor_grad`.
- The critic predicts a 255-bin two-hot distribution over symlog(return) (2023 `jaxutils.DiscDist`) or,
  with `critic_twohot="symexp"`, over the return itself on symexp-spaced bins (HEAD symexp_twohot, whose
  prediction is the distribution's mean rather than symexp of its symlog mean; `TwoHotCritic`), is
  regularised towards a slow EMA copy of itself (2023 critic_slowreg logprob, slow_critic_fraction 0.02),
  and the λ-return bootstraps from the fast critic unless `slow_target` (2023 and HEAD both default).
- MLPs are Linear -> LayerNorm -> SiLU (2023 `norm: layer, act: silu`); the critic's output layer starts at
  zero (outscale 0.0), so its first predictions are exactly 0.

Evaluation plays the actor's mean (Dreamer v1's protocol) unless `eval_policy="sample"`, as DreamerV3 (2023
Agent.policy mode='eval' and HEAD both sample). `actor_mean_reg` (default 0) is not DreamerV3: SAC's pull of the
pre-tanh mean towards 0, an option against a mean stuck at the bound.

`replay_value` > 0 adds HEAD's replay-value loss (`repl_loss`, loss scale repval 0.3): the critic also learns
at the replayed posterior states, towards λ-returns of the *real* rewards that bootstrap from the imagined
λ-return at each of those states, so its values stay tied to what the environment paid. Unlike HEAD
(repval_grad: True) the states are detached: the critic's loss does not shape the representation.

Not here: unimix (DreamerV3 mixes 1% uniform into *categorical* distributions, the discrete actions and
latents; a continuous actor has none, its std floor plays that part), a continuation head (DMC has no
terminals: the discount is the constant `gamma` = 1 - 1/333), and
DreamerV3's optimiser (LaProp, AGC): the Agent's Adam and learning rates are shared with Dreamer v1.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from btrl.behavior.actor_critic import exploring_action, frozen, lambda_return
from btrl.errors import ConfigError
from btrl.networks import TwoHotHead, norm_mlp
from btrl.world_model.fast import MaybeCompiled
from btrl.world_model.rssm import LatentState

ACTOR_GRADS = ("reinforce", "backprop")
EVAL_POLICIES = ("mean", "sample")


def check_evaluation_policy(behavior: nn.Module, policy: str, source: str) -> None:
    """Refuse (ConfigError, naming `source`) a policy that is not one of EVAL_POLICIES, or a behaviour without one."""
    if policy not in EVAL_POLICIES:
        raise ConfigError(f"{source} must be one of {', '.join(EVAL_POLICIES)}, got {policy!r}")
    if not hasattr(behavior, "eval_policy"):
        raise ConfigError(f"{source} needs a behaviour with an evaluation policy to choose (behavior=dreamer_v3); "
                          f"{type(behavior).__name__} always plays its mode")


@contextmanager
def evaluating_with(behavior: nn.Module, policy: str | None, source: str = "policy") -> Iterator[str]:
    """Within the block `behavior` evaluates with `policy`, its own again after; yields the policy's name.

    None keeps the behaviour's own (`mean` for one without an eval_policy, as Dreamer v1's always plays its mode).
    """
    if policy is None:
        yield getattr(behavior, "eval_policy", "mean")
        return
    check_evaluation_policy(behavior, policy, source)
    own, behavior.eval_policy = behavior.eval_policy, policy
    try:
        yield policy
    finally:
        behavior.eval_policy = own


class PercentileNormalizer(nn.Module):
    """EMA of the batch's low and high percentiles; scale = max(floor, high − low) (2023 Moments perc_ema).

    The EMAs start at 0 and are not debiased (2023; HEAD's `debias: False`), so early on the floor holds.
    """

    def __init__(self, decay: float = 0.99, low: float = 5.0, high: float = 95.0, floor: float = 1.0):
        super().__init__()
        if not (0.0 <= decay < 1.0 and 0.0 <= low < high <= 100.0 and floor > 0):
            raise ConfigError(f"bad return normaliser: decay {decay} (in [0, 1)), percentiles {low} < {high} "
                              f"(in [0, 100]), floor {floor} (> 0)")
        self.decay, self.floor = decay, floor
        self.register_buffer("quantiles", torch.tensor([low, high]) / 100.0)
        self.register_buffer("low", torch.zeros(()))
        self.register_buffer("high", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Move the EMAs towards the percentiles of x (any shape); a non-finite batch leaves them as they are."""
        low, high = torch.quantile(x.detach().float().reshape(-1), self.quantiles)  # numpy's linear rule
        for buffer, value in ((self.low, low), (self.high, high)):
            new = self.decay * buffer + (1 - self.decay) * value
            # No host sync: a skipped (non-finite) update must not poison the statistics for good.
            buffer.copy_(torch.where(torch.isfinite(new), new, buffer))

    def scale(self) -> Tensor:
        """max(floor, high − low), a scalar tensor."""
        return torch.clamp(self.high - self.low, min=self.floor)


def normal_log_prob(action: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """log N(action; mean, std) summed over the last dim: (..., A) -> (...)."""
    z = (action - mean) / std
    return (-0.5 * z.pow(2) - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


def normal_entropy(std: Tensor) -> Tensor:
    """Entropy of independent Normals with std (..., A), summed over the last dim."""
    return (0.5 * math.log(2 * math.pi * math.e) + std.log()).sum(-1)


class BoundedNormalActor(nn.Module):
    """Normal(tanh(μ), σ) with σ = (max − min)·sigmoid(s + 2) + min, independent over action dims."""

    def __init__(self, feat_dim: int, action_dim: int, units: int = 400, layers: int = 4, min_std: float = 0.1,
                 max_std: float = 1.0):
        super().__init__()
        if not 0 < min_std < max_std:
            raise ConfigError(f"behavior.min_std and max_std must satisfy 0 < min_std < max_std, got "
                              f"{min_std}, {max_std}")
        self.net = norm_mlp(feat_dim, 2 * action_dim, units, layers)
        self.min_std, self.max_std = min_std, max_std

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pre-tanh mean μ, mean tanh(μ) and std (..., A) of the policy at feat (..., F)."""
        raw_mean, raw_std = self.net(feat).float().chunk(2, dim=-1)
        # +2: σ starts near its top, a broad policy (2023 nets.py and HEAD heads.py).
        std = (self.max_std - self.min_std) * torch.sigmoid(raw_std + 2.0) + self.min_std
        return raw_mean, torch.tanh(raw_mean), std

    def mean_std(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and std (..., A) of the policy at feat (..., F)."""
        return self(feat)[1:]

    def rsample(self, feat: Tensor, noise: Tensor) -> Tensor:
        """mean + std·noise for the standard-normal draw noise (..., A); unbounded (clip before use)."""
        mean, std = self.mean_std(feat)
        return mean + std * noise

    def log_prob(self, feat: Tensor, action: Tensor) -> Tensor:
        """log π(action | feat), summed over action dims (...,)."""
        return normal_log_prob(action, *self.mean_std(feat))

    def entropy(self, feat: Tensor) -> Tensor:
        """Closed-form entropy of the Normal (...,); it depends on σ alone."""
        return normal_entropy(self.mean_std(feat)[1])

    def mode(self, feat: Tensor) -> Tensor:
        """The evaluation action: the mean tanh(μ)."""
        return self.mean_std(feat)[0]


# The critic is the shared two-hot head; the name stays for checkpoints, tests and users.
TwoHotCritic = TwoHotHead


class DreamerV3Behavior(nn.Module):
    """DreamerV3's actor-critic learned from imagined rollouts of `horizon` steps from every posterior state."""

    def __init__(self, feat_dim: int, action_dim: int, horizon: int = 15, gamma: float = 0.997,
                 lambda_: float = 0.95, actor_units: int = 400, actor_layers: int = 4, critic_units: int = 400,
                 critic_layers: int = 3, min_std: float = 0.1, max_std: float = 1.0, actor_entropy: float = 3e-4,
                 actor_grad: str = "reinforce", actor_mean_reg: float = 0.0, bins: int = 255,
                 critic_twohot: str = "symlog", slow_critic_rate: float = 0.02, slow_critic_reg: float = 1.0,
                 slow_target: bool = False,
                 return_decay: float = 0.99, return_low: float = 5.0, return_high: float = 95.0,
                 return_floor: float = 1.0, replay_value: float = 0.0, eval_policy: str = "mean",
                 compile: bool = False):
        super().__init__()
        if horizon < 1:
            raise ConfigError(f"behavior.horizon must be a positive integer, got {horizon}")
        if not 0.0 <= gamma <= 1.0 or not 0.0 <= lambda_ <= 1.0:
            raise ConfigError(f"behavior.gamma and behavior.lambda_ must lie in [0, 1], got {gamma}, {lambda_}")
        if eval_policy not in EVAL_POLICIES:
            raise ConfigError(f"behavior.eval_policy must be one of {', '.join(EVAL_POLICIES)}, got {eval_policy!r}")
        if actor_grad not in ACTOR_GRADS:
            raise ConfigError(f"behavior.actor_grad must be one of {', '.join(ACTOR_GRADS)}, got {actor_grad!r}")
        if (actor_entropy < 0 or actor_mean_reg < 0 or slow_critic_reg < 0 or replay_value < 0
                or not 0 < slow_critic_rate <= 1):
            raise ConfigError(f"behavior.actor_entropy, actor_mean_reg, slow_critic_reg and replay_value must be "
                              f">= 0 and slow_critic_rate in (0, 1], got {actor_entropy}, {actor_mean_reg}, "
                              f"{slow_critic_reg}, {replay_value}, {slow_critic_rate}")
        self.horizon, self.gamma, self.lambda_ = horizon, gamma, lambda_
        self.actor_entropy, self.actor_grad, self.actor_mean_reg = actor_entropy, actor_grad, actor_mean_reg
        self.slow_critic_rate, self.slow_critic_reg, self.slow_target = slow_critic_rate, slow_critic_reg, slow_target
        self.action_dim, self.eval_policy, self.replay_value = action_dim, eval_policy, replay_value
        self.actor = BoundedNormalActor(feat_dim, action_dim, actor_units, actor_layers, min_std, max_std)
        self.critic = TwoHotCritic(feat_dim, critic_units, critic_layers, bins, critic_twohot)
        # Not an optimizer's parameters (Agent.configure_optimizers takes actor and critic), but in the
        # state_dict, so a resumed run continues with the same slow critic.
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.return_norm = PercentileNormalizer(return_decay, return_low, return_high, return_floor)
        self.compile_steps(compile)

    def compile_steps(self, enabled: bool = True, mode: str | None = None) -> None:
        """torch.compile the imagination step (actor + prior, one graph); eager after one warning if it fails."""
        self._step = MaybeCompiled(self._imagine_step, enabled, mode, name="imagination step")

    def _imagine_step(self, rssm: nn.Module, feat: Tensor, stoch: Tensor, deter: Tensor, action_noise: Tensor,
                      state_noise: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One imagined step from feat (N, F) -> next (feat, stoch, deter) and the sampled action (N, A)."""
        action = self.actor.rsample(feat, action_noise)  # (N, A), unbounded
        # Into [-1, 1] for the dynamics, by a factor without gradient (2023 RSSM action_clip): the world model
        # never saw actions outside the box, and the pathwise gradient still flows.
        clipped = action * (1.0 / action.detach().abs().clamp(min=1.0))
        prior = rssm.prior_step(stoch, deter, clipped, state_noise)
        return prior.feat, prior.stoch, prior.deter, action

    def imagine(self, rssm: nn.Module, start: LatentState) -> tuple[Tensor, Tensor]:
        """Features (H+1, N, F) of a rollout from start (N, ...) and the actions (H, N, A) taken from feat[:-1]."""
        feat, stoch, deter = start.feat, start.stoch, start.deter
        feats, actions = [feat], []
        for _ in range(self.horizon):
            action_noise = torch.randn(*stoch.shape[:-1], self.action_dim, device=feat.device)
            state_noise = rssm.noise_like(stoch)
            feat, stoch, deter, action = self._step(rssm, feat, stoch, deter, action_noise, state_noise)
            feats.append(feat)
            actions.append(action)
        return torch.stack(feats, 0), torch.stack(actions, 0)

    def _rollout(self, world_model: nn.Module, start: LatentState) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Imagined features (H+1, N, F), actions (H, N, A), rewards (H, N) and bootstrap values (H+1, N)."""
        target_critic = self.slow_critic if self.slow_target else self.critic
        if self.actor_grad == "reinforce":
            # The score-function gradient needs no path through the dynamics: imagine without a graph.
            with torch.no_grad():
                feat, action = self.imagine(world_model.rssm, start)
                return feat, action, world_model.reward(feat[1:]).float(), target_critic(feat)
        with frozen(world_model, self.critic):  # backprop: the return's gradient reaches only the actor
            feat, action = self.imagine(world_model.rssm, start)
            return feat, action, world_model.reward(feat[1:]).float(), target_critic(feat)

    def loss(self, world_model: nn.Module, start: LatentState, replay_reward: Tensor | None = None
             ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Actor and critic losses from rollouts that start at `start` (any leading dims, detached here).

        replay_reward (B, T): the rewards replayed with posterior states `start` (B, T, ...), reward[t] paid on
        arriving at t; with `replay_value` > 0 the critic also learns from them (`replay_value_loss`).
        A training step: each call also advances the return normaliser and the slow critic.
        """
        replay = start.detach()
        start = replay.reshape(-1)  # (N, ...) with N = B·T
        feat, action, reward, value = self._rollout(world_model, start)  # (H+1,N,F) (H,N,A) (H,N) (H+1,N)
        # float32 under any autocast (reward and value are float32 from _rollout): bf16 makes γ = 0.997 0.99609375.
        discount = torch.full_like(reward, self.gamma, dtype=torch.float32)  # (H, N)
        returns = lambda_return(reward, value[1:], discount, value[-1], self.lambda_)  # (H, N), for feat[:-1]
        # Later steps of a rollout count less, as in the discounted return (2023 traj['weight']).
        weight = torch.cumprod(torch.cat([torch.ones_like(discount[:1]), discount[:-1]]), 0)
        self.return_norm.update(returns)
        scale = self.return_norm.scale()
        states = feat[:-1].detach()  # the policy and critic are trained at the imagined states, not through them
        raw_mean, mean, std = self.actor(states)  # (H, N, A) each
        entropy = normal_entropy(std)  # (H, N)
        if self.actor_grad == "reinforce":
            advantage = ((returns - value[:-1]) / scale).detach()  # (2023 ImagActorCritic.loss; HEAD imag_loss)
            objective = normal_log_prob(action.detach(), mean, std) * advantage
        else:
            # The pathwise gradient of R/S; the baseline v(s_t) only reduces the variance of REINFORCE.
            objective = returns / scale
        # Not DreamerV3: a pull of the pre-tanh mean towards 0 (SAC's policy regulariser, Haarnoja et al. 2018,
        # mean_reg). At |μ| ≈ 3.7, where cartpole's plateau actors sit, tanh' ≈ 0.002 leaves the return almost no
        # gradient on μ; the penalty keeps μ where the return can still move it. 0 (default) is DreamerV3.
        penalty = self.actor_mean_reg * 0.5 * raw_mean.pow(2).sum(-1)  # (H, N)
        actor_loss = -(weight * (objective + self.actor_entropy * entropy - penalty)).mean()

        logits = self.critic.logits(states)  # (H, N, K): one forward for both targets
        with torch.no_grad():
            slow_value = self.slow_critic(states)
        critic_loss = self.critic.cross_entropy(logits, returns)  # (H, N)
        # Towards the slow critic's own prediction (2023 critic_slowreg logprob): damps the critic's drift.
        critic_loss = critic_loss + self.slow_critic_reg * self.critic.cross_entropy(logits, slow_value)
        critic_loss = (weight * critic_loss).mean()
        metrics = self._metrics(start, returns, reward, value, entropy, scale)
        if self.replay_value > 0:
            if replay_reward is None:
                raise ValueError("behavior.replay_value > 0 needs the replayed rewards (replay_reward)")
            replay_loss, replay_returns = self.replay_value_loss(replay, replay_reward, returns[0].detach())
            critic_loss = critic_loss + self.replay_value * replay_loss
            metrics["critic/replay_loss"] = replay_loss.detach()
            metrics["critic/replay_return"] = replay_returns.mean()
        self._update_slow_critic()
        metrics["actor/raw_mean_abs"] = raw_mean.detach().abs().mean()
        return actor_loss, critic_loss, metrics

    def replay_value_loss(self, replay: LatentState, reward: Tensor, imagined: Tensor) -> tuple[Tensor, Tensor]:
        """The critic's loss at replayed states (B, T, ...) towards λ-returns of the real rewards (B, T).

        imagined (B·T,): the imagined λ-return from each replayed state, the bootstrap of the replayed return
        G_t = r_{t+1} + γ((1 − λ) G^imag_{t+1} + λ G_{t+1}), G_{T-1} = G^imag_{T-1} (HEAD `repl_loss` and its
        `lambda_return(..., boot)`, which ignores the critic). Replay windows never cross an episode and DMC
        never terminates, so every step continues. Returns the loss and the targets (T-1, B).
        """
        batch, length = replay.shape
        if reward.shape != (batch, length) or length < 2:
            raise ValueError(f"replay_reward must be (B, T) = {(batch, length)} with T >= 2, got {tuple(reward.shape)}")
        boot = imagined.reshape(batch, length).t()  # (T, B), time-major like the imagination
        real = reward.detach().float().t()[1:]  # (T-1, B): reward[t] is paid on arriving at t
        targets = lambda_return(real, boot[1:], torch.full_like(real, self.gamma, dtype=torch.float32), boot[-1],
                                self.lambda_)  # (T-1, B)
        states = replay.feat.transpose(0, 1)[:-1]  # (T-1, B, F): the states each target starts from
        logits = self.critic.logits(states)
        with torch.no_grad():
            slow_value = self.slow_critic(states)
        loss = self.critic.cross_entropy(logits, targets) + self.slow_critic_reg * self.critic.cross_entropy(
            logits, slow_value)
        return loss.mean(), targets

    @torch.no_grad()
    def _update_slow_critic(self) -> None:
        # Here, not after the optimizer step: only the Trainer steps optimizers and it has no per-module
        # post-step hook, so the EMA mixes in the critic as it was before this update — a lag of one update
        # at a time constant of 1 / slow_critic_rate (50) updates.
        # One _foreach kernel over all tensors (on CUDA a launch or two instead of two per parameter).
        torch._foreach_lerp_(list(self.slow_critic.parameters()), [p.detach() for p in self.critic.parameters()],
                             self.slow_critic_rate)

    @torch.no_grad()
    def _metrics(self, start: LatentState, returns: Tensor, reward: Tensor, value: Tensor, entropy: Tensor,
                 scale: Tensor) -> dict[str, Tensor]:
        # Share of start states whose eval action is pinned at the bound (as for Dreamer v1).
        saturated = (self.actor.mode(start.feat).abs() > 0.99).float().mean()
        _, std = self.actor.mean_std(start.feat)
        return {"actor/mode_saturated": saturated, "actor/std": std.mean(), "actor/entropy": entropy.mean(),
                "actor/imagined_return": returns.detach().mean(), "actor/imagined_reward": reward.detach().mean(),
                "actor/return_scale": scale, "actor/return_low": self.return_norm.low.clone(),
                "actor/return_high": self.return_norm.high.clone(), "critic/value": value[:-1].detach().mean()}

    @torch.no_grad()
    def act(self, feat: Tensor, explore: bool, noise: float, draws: Tensor | None = None) -> Tensor:
        """Action for feat (N, F): a policy sample plus Gaussian `noise` (the Agent's); when evaluating, the
        mean (`eval_policy=mean`, Dreamer v1's) or a policy sample without the extra noise (`sample`: DreamerV3's,
        2023 Agent.policy mode='eval' and HEAD both sample)."""
        if not explore:
            if self.eval_policy == "mean":
                return self.actor.mode(feat)
            return exploring_action(self.actor, feat, self.action_dim, 0.0)
        return exploring_action(self.actor, feat, self.action_dim, noise, draws)
