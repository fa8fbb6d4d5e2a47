"""Behaviour learner: λ-returns against their recursion, and gradient isolation of the actor step."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from btrl.behavior import ActorCritic, frozen, lambda_return


def explicit_lambda_return(reward, value, discount, bootstrap, lam):
    """G_t = r_t + γ_t ((1 − λ) v_t + λ G_{t+1}), G_H = bootstrap, written out with python floats."""
    horizon, n = reward.shape
    out = np.zeros((horizon, n))
    for j in range(n):
        nxt = bootstrap[j]
        for t in reversed(range(horizon)):
            nxt = reward[t, j] + discount[t, j] * ((1 - lam) * value[t, j] + lam * nxt)
            out[t, j] = nxt
    return out


def test_lambda_return_matches_explicit_recursion():
    rng = np.random.default_rng(0)
    reward, value = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    discount = rng.uniform(0.5, 1.0, size=(7, 3))
    bootstrap = rng.normal(size=3)
    for lam in (0.0, 0.5, 0.95, 1.0):
        got = lambda_return(*(torch.tensor(x) for x in (reward, value, discount, bootstrap)), lam)
        np.testing.assert_allclose(got.numpy(), explicit_lambda_return(reward, value, discount, bootstrap, lam),
                                   rtol=1e-12)


def test_lambda_return_limits():
    reward = torch.ones(4, 1)
    value = torch.full((4, 1), 10.0)
    discount = torch.full((4, 1), 0.9)
    # λ = 0: one-step TD targets r + γ v.
    np.testing.assert_allclose(lambda_return(reward, value, discount, value[-1], 0.0).numpy(), 1 + 0.9 * 10)
    # λ = 1: the discounted Monte-Carlo return with bootstrap at the end.
    mc = sum(0.9 ** k for k in range(4)) + 0.9 ** 4 * 10
    assert lambda_return(reward, value, discount, value[-1], 1.0)[0, 0].item() == pytest.approx(mc)


def test_frozen_restores_requires_grad():
    net = torch.nn.Linear(2, 2)
    net.bias.requires_grad_(False)
    with frozen(net):
        assert not any(p.requires_grad for p in net.parameters())
    assert net.weight.requires_grad and not net.bias.requires_grad


def _tiny_agent(behavior_cls=None, **behavior_kwargs):
    """Tiny world model + behaviour (`behavior_cls`, default ActorCritic); shared with test_behavior_v3."""
    from btrl.agent import Agent
    from btrl.objectives.barlow import BarlowTwinsObjective
    from btrl.world_model import WorldModel

    torch.manual_seed(0)
    objective = functools.partial(BarlowTwinsObjective, proj_dim=16)
    world_model = WorldModel(obs_shape=(3, 64, 64), action_dim=2, objective=objective, cnn_depth=4,
                             deter=16, stoch=8, hidden=16, reward_units=16)
    behavior = (behavior_cls or ActorCritic)(world_model.rssm.feat_dim, 2, horizon=4, actor_units=16,
                                             actor_layers=2, critic_units=16, critic_layers=2, **behavior_kwargs)
    return Agent(world_model, behavior)


def _batch(b=3, t=6):
    g = torch.Generator().manual_seed(1)
    return {"obs": torch.randint(0, 255, (b, t, 64, 64, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(b, t, 2, generator=g) * 2 - 1, "reward": torch.rand(b, t, generator=g),
            "is_first": torch.zeros(b, t, dtype=torch.bool).index_fill_(1, torch.tensor([0]), True)}


def test_actor_step_leaves_world_model_and_critic_unchanged():
    agent = _tiny_agent()
    optimizers = agent.configure_optimizers()
    losses, _ = agent.training_step(_batch())
    before = {n: p.detach().clone() for n, p in agent.named_parameters()}
    losses["actor"].backward()
    # Only actor parameters may receive gradient from the actor loss.
    for name, p in agent.named_parameters():
        if not name.startswith("behavior.actor."):
            assert p.grad is None or torch.count_nonzero(p.grad) == 0, name
    assert any(p.grad is not None and torch.count_nonzero(p.grad) for p in agent.behavior.actor.parameters())
    optimizers["actor"].optimizer.step()
    for name, p in agent.named_parameters():
        if not name.startswith("behavior.actor."):
            assert torch.equal(before[name], p.detach()), f"{name} changed in an actor step"
    assert any(not torch.equal(before[n], p) for n, p in agent.named_parameters() if n.startswith("behavior.actor."))


def test_critic_loss_reaches_only_the_critic():
    agent = _tiny_agent()
    losses, _ = agent.training_step(_batch())
    losses["critic"].backward()
    for name, p in agent.named_parameters():
        if not name.startswith("behavior.critic."):
            assert p.grad is None, f"critic loss reached {name}"
    assert all(p.grad is not None for p in agent.behavior.critic.parameters())


def test_act_modes():
    agent = _tiny_agent()
    obs = torch.randint(0, 255, (2, 64, 64, 3), dtype=torch.uint8)
    state = agent.initial_state(2, torch.device("cpu"))
    # The posterior latent is a sample; given the same latent, the evaluation action is the mode.
    torch.manual_seed(3)
    a_eval, _ = agent.act(obs, state, explore=False)
    torch.manual_seed(3)
    a_eval2, _ = agent.act(obs, state, explore=False)
    torch.manual_seed(3)
    a_expl, _ = agent.act(obs, state, explore=True)
    assert a_eval.shape == (2, 2) and torch.equal(a_eval, a_eval2)
    assert a_expl.abs().max() <= 1.0 and not torch.equal(a_eval, a_expl)


def test_sample_entropy_is_minus_log_prob_of_the_drawn_action():
    from torch.distributions import Normal, TanhTransform

    agent = _tiny_agent()
    actor = agent.behavior.actor
    g = torch.Generator().manual_seed(4)
    feat, noise = torch.randn(7, agent.world_model.rssm.feat_dim, generator=g), torch.randn(7, 2, generator=g)
    mean, std = actor._mean_std(feat)
    x = mean + noise * std
    expected = -(Normal(mean, std).log_prob(x) - TanhTransform().log_abs_det_jacobian(x, torch.tanh(x))).sum(-1)
    torch.testing.assert_close(actor.sample_entropy(feat, noise), expected, rtol=1e-5, atol=1e-5)
    # The same draw through the distribution object gives the same action.
    torch.testing.assert_close(actor.rsample(feat, noise), torch.tanh(x))


def test_negative_actor_entropy_is_refused():
    from btrl.errors import ConfigError

    with pytest.raises(ConfigError, match="actor_entropy"):
        ActorCritic(8, 2, actor_entropy=-1e-3)


def test_entropy_bonus_pulls_a_saturated_actor_back():
    """Near saturation the return's gradient through tanh is ~0; the bonus must push the mean toward 0 and std up."""
    grads = {}
    for coef in (0.0, 1e-2):
        agent = _tiny_agent(actor_entropy=coef)
        last = agent.behavior.actor.net[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias[:2] = 5.0    # mean = 5·tanh(1) ≈ 3.8 -> actions ≈ 0.999
            last.bias[2:] = -5.0   # small std
        losses, metrics = agent.training_step(_batch())
        assert ("actor/entropy" in metrics) == (coef > 0)
        losses["actor"].backward()
        grads[coef] = last.bias.grad.clone()
    bonus = grads[1e-2] - grads[0.0]  # the entropy term's own gradient
    assert torch.all(bonus[:2] > 0), bonus  # descent lowers the mean, out of saturation
    assert torch.all(bonus[2:] < 0), bonus  # descent widens the policy


def test_mode_saturated_metric_counts_states_whose_eval_action_is_at_the_bound():
    for bias, expected in ((5.0, 1.0), (0.0, 0.0)):
        agent = _tiny_agent()
        last = agent.behavior.actor.net[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias[:2] = bias  # mean = 5·tanh(bias/5): 3.8 gives actions of 0.999, 0 gives 0
        _, metrics = agent.training_step(_batch())
        assert metrics["actor/mode_saturated"].item() == expected


@pytest.mark.parametrize("behavior", ["dreamer_v1", "dreamer_v3"])
def test_returns_discount_and_weights_stay_float32_under_bf16_autocast(behavior, monkeypatch):
    """Under bf16 autocast γ = 0.99 used to become bf16's 0.98828125 and the λ-returns were bf16."""
    import btrl.behavior.actor_critic as v1_module
    import btrl.behavior.dreamer_v3 as v3_module

    module = v1_module if behavior == "dreamer_v1" else v3_module
    seen = []

    def recording_lambda_return(reward, value, discount, bootstrap, lambda_):
        returns = lambda_return(reward, value, discount, bootstrap, lambda_)
        seen.append((discount, returns))
        return returns

    monkeypatch.setattr(module, "lambda_return", recording_lambda_return)
    agent = _tiny_agent(None if behavior == "dreamer_v1" else v3_module.DreamerV3Behavior, gamma=0.99)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses, metrics = agent.training_step(_batch())
    discount, returns = seen[0]  # the imagined rollout's
    assert discount.dtype == torch.float32 and returns.dtype == torch.float32
    assert torch.all(discount == torch.tensor(0.99, dtype=torch.float32))  # not 0.98828125
    assert losses["actor"].dtype == losses["critic"].dtype == torch.float32
    assert metrics["actor/imagined_return"].dtype == torch.float32


def test_lambda_return_computes_bf16_inputs_in_float32():
    reward = torch.ones(100, 1, dtype=torch.bfloat16)
    discount = torch.full((100, 1), 0.99)  # float32
    got = lambda_return(reward, torch.zeros_like(reward), discount, torch.zeros(1, dtype=torch.bfloat16), 1.0)
    assert got.dtype == torch.float32
    # Σ_{k<100} 0.99^k = 63.40; in bf16 the sum stalls at a few units' resolution.
    assert got[0, 0].item() == pytest.approx((1 - 0.99 ** 100) / 0.01, rel=1e-5)
