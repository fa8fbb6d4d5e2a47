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


def _tiny_agent():
    from btrl.agent import Agent
    from btrl.objectives.barlow import BarlowTwinsObjective
    from btrl.world_model import WorldModel

    torch.manual_seed(0)
    objective = functools.partial(BarlowTwinsObjective, proj_dim=16)
    world_model = WorldModel(obs_shape=(3, 64, 64), action_dim=2, objective=objective, cnn_depth=4,
                             deter=16, stoch=8, hidden=16, reward_units=16)
    behavior = ActorCritic(world_model.rssm.feat_dim, 2, horizon=4, actor_units=16, actor_layers=2,
                           critic_units=16, critic_layers=2)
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
