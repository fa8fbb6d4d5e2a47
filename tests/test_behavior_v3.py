"""DreamerV3 behaviour: percentile normaliser, two-hot critic (both bin layouts), gradient isolation, saturation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from btrl.behavior import DreamerV3Behavior, PercentileNormalizer, TwoHotCritic, symexp, symlog, two_hot
from btrl.errors import ConfigError
from btrl.world_model.rssm import RSSMState
from test_behavior import _batch  # noqa: F401  (one tiny batch and agent for both behaviours)
from test_behavior import _tiny_agent as tiny_agent


# ---------------------------------------------------------------------------------- return normaliser
def test_percentile_normaliser_matches_numpy_over_a_stream_of_batches():
    """EMA of np.percentile(x, 5) and (x, 95), from 0, decay 0.99; scale max(1, high − low)."""
    rng = np.random.default_rng(0)
    norm = PercentileNormalizer(decay=0.99, low=5.0, high=95.0, floor=1.0)
    low = high = 0.0
    floors = 0
    for step in range(300):
        # Small returns first (the floor holds), then a wide, shifted, skewed distribution.
        x = rng.normal(size=(15, 64)) * (0.1 if step < 100 else 30.0) + (0 if step < 100 else 50.0)
        x[0, :3] = rng.exponential(200.0, size=3)  # outliers the percentiles must ignore
        norm.update(torch.tensor(x, dtype=torch.float32))
        low = 0.99 * low + 0.01 * np.percentile(x, 5)
        high = 0.99 * high + 0.01 * np.percentile(x, 95)
        assert norm.low.item() == pytest.approx(low, rel=1e-4, abs=1e-5)
        assert norm.high.item() == pytest.approx(high, rel=1e-4, abs=1e-5)
        assert norm.scale().item() == pytest.approx(max(1.0, high - low), rel=1e-4)
        floors += high - low < 1.0
    assert floors >= 100 and norm.scale().item() > 10  # both regimes were met


def test_percentile_normaliser_ignores_a_non_finite_batch():
    norm = PercentileNormalizer()
    norm.update(torch.arange(100.0))
    before = (norm.low.clone(), norm.high.clone())
    norm.update(torch.full((10,), float("nan")))
    assert torch.equal(norm.low, before[0]) and torch.equal(norm.high, before[1])


# ------------------------------------------------------------------------------------ two-hot critic
def test_symlog_inverts():
    x = torch.tensor([-1e6, -3.0, -1e-3, 0.0, 2e-4, 1.0, 7.5, 1e8], dtype=torch.float64)
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-12, atol=0)


def test_two_hot_round_trips_through_the_expected_bin():
    bins = torch.linspace(-20.0, 20.0, 255, dtype=torch.float64)
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.normal(0, 1, 200), rng.normal(0, 1000, 200), [0.0, 1.0, -1.0, 1e6, -1e6]])
    values = torch.tensor(values)
    values = torch.cat([values, symexp(bins[[0, 1, 127, 253, 254]])])  # exactly on bins, the ends included
    target = two_hot(symlog(values), bins)  # (V, K)
    assert torch.all(target >= 0) and torch.allclose(target.sum(-1), torch.ones(len(values), dtype=bins.dtype))
    assert torch.all((target > 0).sum(-1) <= 2)
    nonzero = [torch.nonzero(row).flatten() for row in target]
    assert all(len(i) == 1 or i[1] - i[0] == 1 for i in nonzero)  # two neighbouring bins
    torch.testing.assert_close(symexp(target @ bins), values, rtol=1e-9, atol=1e-12)


def test_two_hot_clips_values_beyond_the_bins():
    bins = torch.linspace(-20.0, 20.0, 255)
    target = two_hot(torch.tensor([-25.0, 30.0]), bins)
    assert target[0, 0] == 1 and target[1, -1] == 1


def _encoded(critic: TwoHotCritic, target: torch.Tensor) -> torch.Tensor:
    """The two-hot target each layout trains on: of symlog(target) for symlog bins, of target for symexp bins."""
    return two_hot(symlog(target) if critic.twohot == "symlog" else target, critic.bins)


@pytest.mark.parametrize("twohot", ["symlog", "symexp"])
def test_critic_loss_is_cross_entropy_against_the_two_hot_target(twohot):
    torch.manual_seed(0)
    critic = TwoHotCritic(6, units=8, layers=1, twohot=twohot)
    nn.init.normal_(critic.net[-1].weight)  # away from the all-zero output of a fresh critic
    feat, target = torch.randn(5, 7, 6), torch.randn(5, 7) * 50
    expected = F.cross_entropy(critic.logits(feat).flatten(0, 1), _encoded(critic, target).flatten(0, 1),
                               reduction="none").reshape(5, 7)
    torch.testing.assert_close(critic.loss(feat, target), expected)


@pytest.mark.parametrize("bins", [255, 8])
def test_symexp_bins_are_heads_layout_and_round_trip_in_raw_value(bins):
    """symexp of an equally spaced half-grid over [-20, 0], mirrored; two-hot of a value has it as its mean."""
    critic = TwoHotCritic(4, units=8, layers=1, bins=bins, twohot="symexp")
    b = critic.bins.double()
    assert len(b) == bins and torch.all(b[1:] >= b[:-1]) and torch.equal(b, -b.flip(0))
    assert b[-1].item() == pytest.approx(math.expm1(20.0), rel=1e-6)
    assert (b == 0).sum().item() == (1 if bins % 2 else 2)  # HEAD's odd count has one zero bin, an even one two
    if bins == 255:  # step 20/127 in symlog: the first bins past 0 at symexp(k · 0.157)
        assert b[128].item() == pytest.approx(math.expm1(20.0 / 127), rel=1e-5)
    values = torch.tensor([-3e5, -50.0, -0.3, 0.0, 0.01, 1.0, 15.0, 80.0, 1234.5, 4e6], dtype=torch.float64)
    target = two_hot(values, b)
    assert torch.allclose(target.sum(-1), torch.ones(len(values), dtype=b.dtype))
    torch.testing.assert_close(target @ b, values, rtol=1e-9, atol=1e-9)


def test_symexp_critic_predicts_the_mean_of_a_spread_belief_where_symlog_falls_short():
    """A critic equally sure of returns 10 and 80 predicts 45 with symexp bins and symexp(mean symlog) = 28.8
    with symlog bins (Jensen's gap, which pulls every uncertain value down)."""
    for twohot, expected in (("symexp", 45.0), ("symlog", math.expm1((math.log1p(10) + math.log1p(80)) / 2))):
        critic = TwoHotCritic(3, units=8, layers=1, twohot=twohot)
        probs = (_encoded(critic, torch.tensor([10.0])) + _encoded(critic, torch.tensor([80.0]))) / 2  # (1, K)
        with torch.no_grad():  # an output layer that emits exactly log(probs), whatever the input
            critic.net[-1].weight.zero_()
            critic.net[-1].bias.copy_(probs[0].clamp(min=1e-30).log())
        assert critic(torch.randn(2, 3)).tolist() == pytest.approx([expected] * 2, rel=1e-4)
    assert expected == pytest.approx(28.8, abs=0.05)


@pytest.mark.parametrize("twohot,expected", [("symexp", 45.0), ("symlog", 28.8)])
def test_a_critic_trained_on_noisy_returns_learns_their_mean_only_with_symexp_bins(twohot, expected):
    """Targets drawn 10 or 80 with equal odds from one state: the trained symexp critic predicts their mean, the
    symlog one symexp(E[symlog G]), 36% below it."""
    torch.manual_seed(0)
    critic = TwoHotCritic(2, units=16, layers=1, twohot=twohot)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-2)
    feat = torch.ones(256, 2)
    for _ in range(300):
        target = torch.where(torch.rand(256) < 0.5, 10.0, 80.0)
        opt.zero_grad()
        critic.loss(feat, target).mean().backward()
        opt.step()
    assert critic(feat[:1]).item() == pytest.approx(expected, rel=0.05)


@pytest.mark.parametrize("twohot", ["symlog", "symexp"])
def test_fresh_critic_predicts_zero(twohot):
    critic = TwoHotCritic(6, units=8, layers=2, twohot=twohot)
    assert torch.equal(critic(torch.randn(4, 6)), torch.zeros(4))


@pytest.mark.parametrize("twohot", ["symlog", "symexp"])
def test_critic_trained_on_a_target_predicts_it(twohot):
    """The loss is minimised where the prediction is the target's two-hot, so the value is recovered."""
    torch.manual_seed(0)
    critic = TwoHotCritic(4, units=16, layers=1, twohot=twohot)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-2)
    feat = torch.eye(4)
    target = torch.tensor([-300.0, -0.5, 2.0, 120.0])
    for _ in range(400):
        opt.zero_grad()
        critic.loss(feat, target).mean().backward()
        opt.step()
    torch.testing.assert_close(critic(feat), target, rtol=0.02, atol=0.02)


# ------------------------------------------------------------------------------------ in the agent
def _tiny_agent(**behavior_kwargs):
    return tiny_agent(DreamerV3Behavior, **behavior_kwargs)


@pytest.mark.parametrize("actor_grad,replay_value", [("reinforce", 0.0), ("backprop", 0.0), ("reinforce", 0.3)])
def test_actor_step_leaves_world_model_and_critic_unchanged(actor_grad, replay_value):
    agent = _tiny_agent(actor_grad=actor_grad, replay_value=replay_value)
    optimizers = agent.configure_optimizers()
    losses, _ = agent.training_step(_batch())
    before = {n: p.detach().clone() for n, p in agent.named_parameters()}
    losses["actor"].backward()
    for name, p in agent.named_parameters():
        if not name.startswith("behavior.actor."):
            assert p.grad is None or torch.count_nonzero(p.grad) == 0, name
    assert any(p.grad is not None and torch.count_nonzero(p.grad) for p in agent.behavior.actor.parameters())
    optimizers["actor"].optimizer.step()
    for name, p in agent.named_parameters():
        if not name.startswith("behavior.actor."):
            assert torch.equal(before[name], p.detach()), f"{name} changed in an actor step"


@pytest.mark.parametrize("actor_grad,replay_value,twohot", [("reinforce", 0.0, "symlog"), ("backprop", 0.0, "symlog"),
                                                             ("reinforce", 0.3, "symlog"), ("backprop", 0.3, "symlog"),
                                                             ("reinforce", 0.3, "symexp")])
def test_critic_loss_reaches_only_the_critic(actor_grad, replay_value, twohot):
    agent = _tiny_agent(actor_grad=actor_grad, replay_value=replay_value, critic_twohot=twohot)
    losses, _ = agent.training_step(_batch())
    losses["critic"].backward()
    for name, p in agent.named_parameters():
        if not name.startswith("behavior.critic."):
            assert p.grad is None, f"critic loss reached {name}"
    assert all(p.grad is not None for p in agent.behavior.critic.parameters())


def test_slow_critic_is_an_ema_of_the_critic_and_no_optimizer_owns_it():
    agent = _tiny_agent(slow_critic_rate=0.02)
    behavior = agent.behavior
    owned = {id(p) for spec in agent.configure_optimizers().values() for p in spec.params}
    assert not any(id(p) in owned or p.requires_grad for p in behavior.slow_critic.parameters())
    with torch.no_grad():
        for p in behavior.critic.parameters():
            p.add_(1.0)
    slow = [p.detach().clone() for p in behavior.slow_critic.parameters()]
    agent.training_step(_batch())
    for old, new, fast in zip(slow, behavior.slow_critic.parameters(), behavior.critic.parameters()):
        torch.testing.assert_close(new, 0.98 * old + 0.02 * fast)
    assert "behavior.slow_critic.net.0.weight" in agent.state_dict()  # a resumed run keeps it
    assert "behavior.return_norm.high" in agent.state_dict()


def test_metrics_and_config_refusals():
    _, metrics = _tiny_agent().training_step(_batch())
    for key in ("actor/return_scale", "actor/entropy", "actor/mode_saturated", "critic/value", "actor/std"):
        assert key in metrics and torch.isfinite(metrics[key])
    assert metrics["actor/return_scale"].item() == 1.0  # the floor: a fresh model's returns are tiny
    for kwargs, match in (({"actor_grad": "pathwise"}, "actor_grad"), ({"min_std": 1.0}, "min_std"),
                          ({"actor_entropy": -1.0}, "actor_entropy"), ({"return_low": 99.0}, "percentiles"),
                          ({"actor_mean_reg": -1.0}, "actor_mean_reg"), ({"eval_policy": "mode"}, "eval_policy"),
                          ({"replay_value": -0.3}, "replay_value"), ({"critic_twohot": "raw"}, "critic_twohot")):
        with pytest.raises(ConfigError, match=match):
            DreamerV3Behavior(8, 2, **kwargs)


# ------------------------------------------------------------------------------------- replay value
def test_replay_value_targets_are_lambda_returns_of_the_real_rewards_bootstrapped_from_imagination():
    """G_t = r_{t+1} + γ((1 − λ) boot_{t+1} + λ G_{t+1}), G_{T-1} = boot_{T-1}, against a numpy loop."""
    torch.manual_seed(3)
    behavior = DreamerV3Behavior(12, 2, gamma=0.9, lambda_=0.8, critic_units=16, critic_layers=2, replay_value=0.3)
    b, t = 3, 6
    replay = RSSMState(torch.zeros(b, t, 4), torch.ones(b, t, 4), torch.randn(b, t, 4), torch.randn(b, t, 8))
    reward = torch.rand(b, t) * 5
    imagined = torch.randn(b * t) * 10  # the imagined λ-return at each replayed state, (B·T,) row-major
    loss, targets = behavior.replay_value_loss(replay, reward, imagined)
    boot, r = imagined.reshape(b, t).numpy().astype(np.float64), reward.numpy().astype(np.float64)
    expected = np.zeros((t - 1, b))
    following = boot[:, t - 1]
    for step in reversed(range(t - 1)):
        following = r[:, step + 1] + 0.9 * (0.2 * boot[:, step + 1] + 0.8 * following)
        expected[step] = following
    np.testing.assert_allclose(targets.numpy(), expected, rtol=1e-5, atol=1e-5)
    # The loss: the critic's cross-entropy at state t towards G_t, plus the pull towards the slow critic.
    states = replay.feat.transpose(0, 1)[:-1]
    logits = behavior.critic.logits(states)
    manual = behavior.critic.cross_entropy(logits, targets) + behavior.critic.cross_entropy(
        logits, behavior.slow_critic(states))
    torch.testing.assert_close(loss, manual.mean())
    with pytest.raises(ValueError, match="replay_reward"):
        behavior.replay_value_loss(replay, reward[:, :-1], imagined)


def test_replay_value_bootstraps_from_the_imagined_return_of_each_start_state(monkeypatch):
    """loss() hands replay_value_loss the λ-return of imagination step 0, i.e. of the replayed state itself."""
    torch.manual_seed(4)
    horizon, gamma, lam, b, t = 3, 0.9, 0.8, 2, 4
    behavior = DreamerV3Behavior(12, 2, horizon=horizon, gamma=gamma, lambda_=lam, critic_units=16,
                                 critic_layers=2, replay_value=0.3)
    n = b * t
    imagined_reward, value = torch.rand(horizon, n), torch.rand(horizon + 1, n) * 3
    rollout = (torch.randn(horizon + 1, n, 12), torch.randn(horizon, n, 2), imagined_reward, value)
    monkeypatch.setattr(behavior, "_rollout", lambda world_model, start: rollout)
    replay = RSSMState(torch.zeros(b, t, 4), torch.ones(b, t, 4), torch.randn(b, t, 4), torch.randn(b, t, 8))
    replay_reward = torch.rand(b, t)
    _, _, metrics = behavior.loss(None, replay, replay_reward)
    r, v = imagined_reward.double().numpy(), value.double().numpy()
    following = v[horizon]
    for step in reversed(range(horizon)):
        following = r[step] + gamma * ((1 - lam) * v[step + 1] + lam * following)
    boot = following.reshape(b, t)  # the imagined return from each replayed state
    real = replay_reward.double().numpy()
    targets, following = [], boot[:, t - 1]
    for step in reversed(range(t - 1)):
        following = real[:, step + 1] + gamma * ((1 - lam) * boot[:, step + 1] + lam * following)
        targets.append(following)
    assert metrics["critic/replay_return"].item() == pytest.approx(np.mean(targets), rel=1e-5)


def test_replay_value_adds_its_weighted_loss_to_the_critic_only():
    losses = {}
    for replay_value in (0.0, 0.5):
        agent = _tiny_agent(replay_value=replay_value)
        torch.manual_seed(7)  # the same imagined rollouts in both
        out, metrics = agent.training_step(_batch())
        losses[replay_value] = {k: v.detach() for k, v in out.items()}
    assert "critic/replay_loss" in metrics and metrics["critic/replay_loss"] > 0
    torch.testing.assert_close(losses[0.5]["critic"], losses[0.0]["critic"] + 0.5 * metrics["critic/replay_loss"])
    torch.testing.assert_close(losses[0.5]["actor"], losses[0.0]["actor"])
    torch.testing.assert_close(losses[0.5]["model"], losses[0.0]["model"])
    agent = _tiny_agent(replay_value=0.5)
    _, _, post = agent.world_model.loss(_batch())
    with pytest.raises(ValueError, match="replayed rewards"):
        agent.behavior.loss(agent.world_model, post)


@pytest.mark.parametrize("twohot", ["symlog", "symexp"])
def test_replay_value_teaches_the_critic_what_the_environment_paid(twohot):
    """Trained on the replay loss alone, with a reward of 1 every step and imagination booting at 0, the critic's
    values at the replayed states approach the targets' λ-returns (1 + γλ + ... : the first state the most)."""
    torch.manual_seed(0)
    behavior = DreamerV3Behavior(12, 2, gamma=0.9, lambda_=0.95, critic_units=32, critic_layers=2,
                                 replay_value=1.0, slow_critic_reg=0.0, critic_twohot=twohot)
    replay = RSSMState(torch.zeros(4, 8, 4), torch.ones(4, 8, 4), torch.randn(4, 8, 4), torch.randn(4, 8, 8))
    optimizer = torch.optim.Adam(behavior.critic.parameters(), lr=3e-3)
    for _ in range(400):
        loss, targets = behavior.replay_value_loss(replay, torch.ones(4, 8), torch.zeros(32))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    values = behavior.critic(replay.feat.transpose(0, 1)[:-1])
    assert targets[0, 0] > 4 and targets[-1, 0] == pytest.approx(1.0)
    torch.testing.assert_close(values, targets, rtol=0.05, atol=0.05)


def test_act_modes_stay_in_the_box():
    agent = _tiny_agent()
    feat = torch.randn(64, agent.world_model.rssm.feat_dim) * 10
    mode = agent.behavior.act(feat, explore=False, noise=0.3)
    assert torch.equal(mode, agent.behavior.act(feat, explore=False, noise=0.3))
    sample = agent.behavior.act(feat, explore=True, noise=0.0)
    assert sample.abs().max() <= 1 and mode.abs().max() < 1 and not torch.equal(sample, mode)


# -------------------------------------------------------------------------------- a saturated actor
A, D = 2, 3


class _ActionIsState(nn.Module):
    """A world whose next stochastic state is the action taken, rewarded −|s|²: the best action is 0."""

    class _RSSM(nn.Module):
        def noise_like(self, stoch):
            return torch.randn_like(stoch)

        def prior_step(self, stoch, deter, action, noise):
            return RSSMState(action, torch.ones_like(action), action, deter)

    def __init__(self):
        super().__init__()
        self.rssm = self._RSSM()

    def reward(self, feat):
        return -feat[..., -A:].pow(2).sum(-1)


def _saturated_actor_grad(actor_grad: str, actor_entropy: float, raw_mean: float = 3.0,
                          actor_mean_reg: float = 0.0) -> torch.Tensor:
    """Gradient of the actor loss on the output bias of an actor whose mean is tanh(raw_mean) everywhere."""
    torch.manual_seed(0)
    start = RSSMState(torch.zeros(4096, A), torch.ones(4096, A), torch.zeros(4096, A), torch.randn(4096, D))
    behavior = DreamerV3Behavior(D + A, A, horizon=5, actor_units=16, actor_layers=2, critic_units=16,
                                 critic_layers=2, actor_grad=actor_grad, actor_entropy=actor_entropy,
                                 actor_mean_reg=actor_mean_reg)
    last = behavior.actor.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[:A] = raw_mean  # eval action tanh(3) = 0.995: at the bound
        last.bias[A:] = -4.0  # std = 0.9 sigmoid(-2) + 0.1 = 0.21: near its floor
    actor_loss, _, metrics = behavior.loss(_ActionIsState(), start)
    assert metrics["actor/mode_saturated"].item() == (1.0 if raw_mean > 2.7 else 0.0)
    actor_loss.backward()
    return last.bias.grad.clone()


@pytest.mark.parametrize("actor_grad", ["reinforce", "backprop"])
def test_a_saturated_actor_is_pulled_back(actor_grad):
    """At the bound the return's gradient still lowers the mean, and the entropy term widens the policy."""
    grad = _saturated_actor_grad(actor_grad, 0.0)
    assert torch.all(grad[:A] > 0), grad  # gradient descent moves the mean towards the better action 0
    # What is left of it is the slope of tanh at the mean, 1 − tanh²(3) ≈ 0.01 of that at an unsaturated mean.
    unsaturated = _saturated_actor_grad(actor_grad, 0.0, raw_mean=0.5)
    ratio = grad[:A] / unsaturated[:A]
    assert torch.all(ratio > 0.003), ratio
    entropy_only = _saturated_actor_grad(actor_grad, 1.0) - grad  # the entropy term's own gradient (× 1/3e-4)
    assert torch.all(entropy_only[A:] < 0), entropy_only  # descent raises the std


@pytest.mark.parametrize("actor_grad", ["reinforce", "backprop"])
def test_the_mean_regulariser_pulls_a_saturated_mean_back_by_its_own_gradient(actor_grad):
    """actor_mean_reg c adds exactly c·μ·mean(weight) to the pre-tanh mean's gradient, and nothing to the std's."""
    plain = _saturated_actor_grad(actor_grad, 0.0)
    regularised = _saturated_actor_grad(actor_grad, 0.0, actor_mean_reg=1e-2)
    gamma, horizon = 0.997, 5  # the behaviour's defaults and the helper's horizon
    mean_weight = sum(gamma ** t for t in range(horizon)) / horizon
    torch.testing.assert_close(regularised[:A] - plain[:A], torch.full((A,), 1e-2 * 3.0 * mean_weight))
    torch.testing.assert_close(regularised[A:], plain[A:])  # the std is left alone
    assert torch.all(regularised[:A] > plain[:A]), (plain, regularised)


def test_sampled_evaluation_draws_from_the_policy_without_the_extra_noise():
    """eval_policy=sample (DreamerV3's evaluation): clip(mean + std·ε), its spread the actor's std, not + noise."""
    agent = _tiny_agent()
    behavior = agent.behavior
    feat = torch.randn(1, agent.world_model.rssm.feat_dim).expand(20_000, -1)
    mean, std = behavior.actor.mean_std(feat[:1])
    behavior.eval_policy = "sample"
    torch.manual_seed(0)
    actions = behavior.act(feat, explore=False, noise=5.0)  # noise must not enter: std stays the actor's
    torch.manual_seed(0)
    expected = (mean + std * torch.randn(20_000, 2 * A)[:, :A]).clamp(-1, 1)
    torch.testing.assert_close(actions, expected)
    assert actions.abs().max() <= 1 and actions.std(0).min() > 0.5 * std.min()
    behavior.eval_policy = "mean"
    torch.testing.assert_close(behavior.act(feat[:1], explore=False, noise=5.0), mean)


def test_a_saturated_actor_still_explores():
    """Noise is added after the tanh: actions at a saturated mean still spread by about the std floor."""
    agent = _tiny_agent()
    last = agent.behavior.actor.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[:A] = 3.0
        last.bias[A:] = -20.0  # std at its floor, 0.1
    feat = torch.randn(20_000, agent.world_model.rssm.feat_dim)
    actions = agent.behavior.act(feat, explore=True, noise=0.0)
    # Normal(0.995, 0.1) clipped at 1: about half the draws land inside, spread over 0.8-1.0.
    inside = actions[actions < 1]
    assert 0.4 < inside.numel() / actions.numel() < 0.6 and inside.std() > 0.05 and inside.min() < 0.8
    assert math.isclose(agent.behavior.actor.mode(feat).mean().item(), math.tanh(3.0), rel_tol=1e-5)


# ------------------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_smoke_run_with_dreamer_v3(tmp_path):
    """`btrl-train behavior=dreamer_v3 experiment=smoke` trains, evaluates, logs and checkpoints."""
    from cli import read_metrics, train

    run_dir = tmp_path / "v3"
    train("behavior=dreamer_v3", "experiment=smoke", f"hydra.run.dir={run_dir}")
    metrics = read_metrics(run_dir)
    assert max(m["step"] for m in metrics) == 400 and any("eval/return" in m for m in metrics)
    logged = [m for m in metrics if "actor/return_scale" in m]
    assert logged and all(math.isfinite(m["loss/actor"]) and m["actor/return_scale"] >= 1 for m in logged)
    ckpt = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=False)
    assert ckpt["counters"]["update_step"] == 8
    assert "behavior.slow_critic.net.0.weight" in ckpt["agent"]


def test_evaluating_with_switches_the_policy_for_the_block_only_and_refuses_what_cannot_be():
    from btrl.behavior.dreamer_v3 import evaluating_with

    behavior = _tiny_agent().behavior
    with pytest.raises(RuntimeError):
        with evaluating_with(behavior, "sample") as name:
            assert name == "sample" and behavior.eval_policy == "sample"
            raise RuntimeError("an episode failed")
    assert behavior.eval_policy == "mean"  # restored after the failure
    with evaluating_with(behavior, None) as name:
        assert name == "mean"
    with pytest.raises(ConfigError, match="--policy must be one of"):
        with evaluating_with(behavior, "mode", "--policy"):
            pass
    with pytest.raises(ConfigError, match="ActorCritic always plays its mode"):
        with evaluating_with(tiny_agent().behavior, "sample"):
            pass


@pytest.mark.parametrize("behavior_updates", [1, 3])
def test_behavior_updates_step_the_actor_and_critic_that_often_per_world_model_update(behavior_updates):
    import types

    from btrl.trainer import Trainer

    trainer = Trainer(device="cpu", behavior_updates=behavior_updates)
    trainer.agent = tiny_agent(DreamerV3Behavior)
    trainer.optimizers = trainer.agent.configure_optimizers()
    trainer.replay = types.SimpleNamespace(sample=lambda b, t: _batch())
    metrics = trainer.update()
    steps = {name: int(next(iter(spec.optimizer.state.values()))["step"])
             for name, spec in trainer.optimizers.items()}
    assert steps == {"model": 1, "actor": behavior_updates, "critic": behavior_updates}
    assert trainer.update_step == 1  # one update on the schedule, however many behaviour steps it holds
    assert {"grad_norm/model", "grad_norm/actor", "loss/actor"} <= set(metrics)


def test_behavior_step_needs_a_training_step_first_and_bad_counts_are_refused():
    from btrl.trainer import Trainer

    with pytest.raises(RuntimeError, match="training_step first"):
        tiny_agent(DreamerV3Behavior).behavior_step()
    for bad in (0, -1, 1.5):
        with pytest.raises(ConfigError, match="trainer.behavior_updates"):
            Trainer(device="cpu", behavior_updates=bad)


def test_a_run_whose_model_stays_non_finite_still_stops_with_extra_behavior_updates(tmp_path):
    # The streak counts updates: finite behaviour steps after a skipped world-model step must not reset it.
    import types

    from btrl.callbacks import InjectNonFinite
    from btrl.trainer import NonFiniteError, Trainer

    trainer = Trainer(device="cpu", behavior_updates=3, max_nonfinite=2, callbacks=[InjectNonFinite(every_from=0)])
    trainer.agent = tiny_agent(DreamerV3Behavior)
    trainer.optimizers = trainer.agent.configure_optimizers()
    trainer.replay = types.SimpleNamespace(sample=lambda b, t: _batch())
    trainer.loggers = types.SimpleNamespace(log_scalars=lambda *a, **k: None)
    trainer.run_dir = tmp_path
    trainer.update()
    assert trainer.nonfinite_streak == 1 and trainer.skipped_updates == 1
    assert not trainer.optimizers["actor"].optimizer.state  # nothing stepped in a skipped update
    with pytest.raises(NonFiniteError, match="2 updates in a row"):
        trainer.update()
