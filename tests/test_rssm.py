"""RSSM: shapes, resets at episode starts, imagination, the free-nats clamp, determinism."""

from __future__ import annotations

import pytest
import torch

from btrl.errors import ConfigError
from btrl.world_model.rssm import RSSM, RSSMState, gaussian_kl

A, E, B, T = 2, 12, 3, 7


def make_rssm() -> RSSM:
    """A tiny RSSM with fixed weights."""
    torch.manual_seed(0)
    return RSSM(action_dim=A, embed_dim=E, deter=16, stoch=6, hidden=10)


@pytest.fixture
def no_noise(monkeypatch: pytest.MonkeyPatch) -> None:
    """Sample stoch = mean, so rollouts that consume the RNG differently can be compared exactly."""
    monkeypatch.setattr(torch, "randn_like", torch.zeros_like)


def test_observe_shapes_and_std_floor() -> None:
    rssm = make_rssm()
    post, prior = rssm.observe(torch.randn(B, T, E), torch.randn(B, T, A), torch.zeros(B, T, dtype=torch.bool))
    for state in (post, prior):
        assert state.shape == (B, T)
        assert state.mean.shape == state.std.shape == state.stoch.shape == (B, T, 6)
        assert state.deter.shape == (B, T, 16)
        assert (state.std > 0.1).all()
    assert rssm.get_feat(post).shape == (B, T, rssm.feat_dim) and rssm.feat_dim == 22
    assert torch.equal(post.deter, prior.deter)  # the posterior only adds o_t to the prior's GRU state


def test_observe_equals_obs_step_loop(no_noise: None) -> None:
    """observe() projects action and embed up front; it must match stepping obs_step by hand."""
    rssm = make_rssm()
    embed, action = torch.randn(B, T, E), torch.randn(B, T, A)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 4] = True
    post, prior = rssm.observe(embed, action, is_first)
    state = rssm.initial(B)
    for t in range(T):
        p, q = rssm.obs_step(state, action[:, t], embed[:, t], is_first[:, t])
        torch.testing.assert_close(p.mean, post.mean[:, t])
        torch.testing.assert_close(q.std, prior.std[:, t])
        torch.testing.assert_close(p.deter, post.deter[:, t])
        state = p


def test_reset_at_episode_start_equals_fresh_sequence(no_noise: None) -> None:
    rssm = make_rssm()
    embed, action = torch.randn(B, T, E), torch.randn(B, T, A)
    k = 3
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, k] = True
    post, prior = rssm.observe(embed, action, is_first)
    fresh_first = torch.zeros(B, T - k, dtype=torch.bool)
    fresh_first[:, 0] = True
    fresh_post, fresh_prior = rssm.observe(embed[:, k:], action[:, k:], fresh_first)
    torch.testing.assert_close(post.feat[:, k:], fresh_post.feat)
    torch.testing.assert_close(prior.mean[:, k:], fresh_prior.mean)
    # ...and the reset really matters: without it the same steps see the earlier history.
    unreset, _ = rssm.observe(embed, action, torch.zeros(B, T, dtype=torch.bool))
    assert not torch.allclose(unreset.feat[:, k:], fresh_post.feat)


def test_reset_with_noise_matches_at_the_reset_step() -> None:
    """With sampling on, the first step after a reset still has the fresh state's distribution."""
    rssm = make_rssm()
    embed, action = torch.randn(B, T, E), torch.randn(B, T, A)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 2] = True
    post, _ = rssm.observe(embed, action, is_first)
    fresh, _ = rssm.obs_step(rssm.initial(B), torch.zeros(B, A), embed[:, 2])
    torch.testing.assert_close(post.mean[:, 2], fresh.mean)
    torch.testing.assert_close(post.std[:, 2], fresh.std)
    torch.testing.assert_close(post.deter[:, 2], fresh.deter)


def test_imagine_shapes_and_zero_horizon() -> None:
    rssm = make_rssm()
    post, _ = rssm.observe(torch.randn(B, T, E), torch.randn(B, T, A), torch.zeros(B, T, dtype=torch.bool))
    start = post.flatten().detach()  # (B*T,)
    policy = torch.nn.Sequential(torch.nn.Linear(rssm.feat_dim, A), torch.nn.Tanh())
    states, actions = rssm.imagine(policy, start, horizon=0)
    assert states.shape == (1, B * T) and actions.shape == (0, B * T, A)
    assert torch.equal(states[0].feat, start.feat)
    states, actions = rssm.imagine(policy, start, horizon=4)
    assert states.shape == (5, B * T) and actions.shape == (4, B * T, A)
    assert torch.equal(states[0].deter, start.deter)
    # Actions are differentiable samples: the policy gets gradients through the imagined rollout.
    states.feat[-1].sum().backward()
    assert policy[0].weight.grad is not None and policy[0].weight.grad.abs().sum() > 0


def test_kl_matches_torch_distributions_and_free_nats_clamp() -> None:
    g = torch.Generator().manual_seed(1)
    def state(scale: float) -> RSSMState:
        mean = scale * torch.randn(4, 5, 6, generator=g)
        std = torch.rand(4, 5, 6, generator=g) + 0.1
        return RSSMState(mean, std, mean, torch.zeros(4, 5, 3))
    post, prior = state(1.0), state(1.0)
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(post.mean, post.std),
                                                 torch.distributions.Normal(prior.mean, prior.std)).sum(-1)
    torch.testing.assert_close(gaussian_kl(post, prior), expected)

    rssm = make_rssm()
    loss, kl = rssm.kl_loss(post, post, free_nats=3.0)
    assert kl.abs() < 1e-6 and loss == 3.0  # identical distributions: clamped to the free nats
    far = RSSMState(prior.mean + 10, prior.std, prior.stoch, prior.deter)
    far.mean.requires_grad_(True)
    loss, kl = rssm.kl_loss(far, prior, free_nats=3.0)
    assert kl > 3.0 and loss == kl
    near = RSSMState(prior.mean.clone().requires_grad_(True), prior.std, prior.stoch, prior.deter)
    loss, _ = rssm.kl_loss(near, prior, free_nats=3.0)
    loss.backward()
    assert near.mean.grad.abs().sum() == 0  # below the free nats the KL gets no gradient (Dreamer v1)


def test_state_helpers() -> None:
    s = RSSMState(torch.randn(2, 3, 4), torch.rand(2, 3, 4), torch.randn(2, 3, 4), torch.randn(2, 3, 5))
    assert s[:, 1].shape == (2,) and s.flatten().shape == (6,) and s.reshape(3, 2).shape == (3, 2)
    assert s.feat.shape == (2, 3, 9)
    stacked = RSSMState.stack([s[:, 0], s[:, 1]], 1)
    assert torch.equal(stacked.deter, s.deter[:, :2])
    assert not s.detach().mean.requires_grad


def test_same_seed_same_losses() -> None:
    def losses() -> torch.Tensor:
        rssm = make_rssm()
        torch.manual_seed(5)
        post, prior = rssm.observe(torch.randn(B, T, E), torch.randn(B, T, A), torch.zeros(B, T, dtype=torch.bool))
        return rssm.kl_loss(post, prior, 0.0)[0]
    assert torch.equal(losses(), losses())


@pytest.mark.parametrize("kwargs", [{"deter": 0}, {"stoch": -1}, {"hidden": 0}, {"min_std": -0.1}])
def test_bad_sizes_raise_config_error(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        RSSM(action_dim=A, embed_dim=E, **kwargs)
