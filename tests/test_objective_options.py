"""The objective options: the (obs, embed, post, prior) signature, objective=none, target=prior, TPC, R2-Dreamer's BT
form, the variance floor, the KL balance and free-nats modes."""

from __future__ import annotations

import math

import pytest
import torch

from btrl.errors import ConfigError
from btrl.objectives import (BarlowTwinsObjective, InfoNCEObjective, NoObjective, ReconstructionObjective,
                             TPCObjective, barlow_twins_loss, info_nce_loss)
from btrl.objectives.barlow import standardize
from btrl.objectives.tpc import gaussian_scores, nce_same_step
from btrl.world_model.rssm import RSSMState, free_nats_kl, gaussian_kl, gaussian_kl_dims
from btrl.world_model.world_model import WorldModel

B, T, E, D, S = 4, 9, 12, 6, 3
OBS = (3, 32, 32)


def states(requires_grad: bool = False, seed: int = 0) -> tuple[RSSMState, RSSMState]:
    g = torch.Generator().manual_seed(seed)

    def state() -> RSSMState:
        mean = torch.randn(B, T, S, generator=g)
        std = torch.rand(B, T, S, generator=g) + 0.2
        parts = [mean, std, mean + std * torch.randn(B, T, S, generator=g), torch.randn(B, T, D, generator=g)]
        return RSSMState(*(p.requires_grad_(requires_grad) for p in parts))
    return state(), state()


def inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(B, T, *OBS, generator=g) - 0.5
    embed = torch.randn(B, T, E, generator=g, requires_grad=True)
    return obs, embed


# ------------------------------------------------------------------------------- the signature, bit for bit
def test_defaults_give_the_same_losses_as_the_feature_only_formulas():
    torch.manual_seed(0)
    obs, embed = inputs()
    post, prior = states()
    feat = post.feat
    btrl = BarlowTwinsObjective(E, D + S, OBS, proj_dim=16, proj_units=8)
    expected = barlow_twins_loss(btrl.embed_proj(embed.flatten(0, 1)), btrl.feat_proj(feat.flatten(0, 1)), 0.01)[0]
    assert torch.equal(btrl.loss(obs, embed, post, prior)[0], expected)

    cvrl = InfoNCEObjective(E, D + S, OBS, dim=8, feat_units=8, embed_units=8, head_activation=False)
    scores = cvrl.feat_net(feat.flatten(0, 1)) @ cvrl.embed_net(embed.flatten(0, 1)).T
    assert torch.equal(cvrl.loss(obs, embed, post, prior)[0], info_nce_loss(scores))

    dreamer = ReconstructionObjective(E, D + S, OBS, depth=4)
    mean = dreamer.decoder(feat)
    nll = 0.5 * (obs - mean).pow(2).sum((2, 3, 4)).mean() + 0.5 * math.log(2 * math.pi) * mean[0, 0].numel()
    assert torch.equal(dreamer.loss(obs, embed, post, prior)[0], nll)


def test_cvrl_heads_end_with_an_elu_by_default():
    cvrl = InfoNCEObjective(E, D + S, OBS, dim=8, feat_units=8, embed_units=8)
    assert isinstance(cvrl.feat_net[-1], torch.nn.ELU) and isinstance(cvrl.embed_net[-1], torch.nn.ELU)
    plain = InfoNCEObjective(E, D + S, OBS, dim=8, feat_units=8, embed_units=8, head_activation=False)
    assert isinstance(plain.feat_net[-1], torch.nn.Linear)


# --------------------------------------------------------------------------------------------- targets
@pytest.mark.parametrize("make", [
    lambda target: BarlowTwinsObjective(E, D + S, OBS, proj_dim=8, proj_units=8, target=target),
    lambda target: InfoNCEObjective(E, D + S, OBS, dim=8, feat_units=8, embed_units=8, target=target),
])
def test_target_prior_contrasts_with_the_prior_and_never_touches_the_posterior(make):
    obs, embed = inputs()
    post, prior = states(requires_grad=True)
    make("prior").loss(obs, embed, post, prior)[0].backward()
    assert prior.stoch.grad.abs().sum() > 0 and embed.grad.abs().sum() > 0
    assert post.stoch.grad is None
    post.deter.grad = prior.stoch.grad = None
    make("posterior").loss(obs, embed, post, prior)[0].backward()
    assert post.stoch.grad.abs().sum() > 0 and prior.stoch.grad is None
    with pytest.raises(ConfigError, match="target"):
        make("future")


# --------------------------------------------------------------------------------------------- none
def test_objective_none_leaves_reward_plus_kl():
    torch.manual_seed(0)
    wm = WorldModel(OBS, 2, lambda **kw: NoObjective(**kw), cnn_depth=4, deter=8, stoch=4, hidden=8,
                    reward_units=8, reward_layers=1)
    batch = {"obs": torch.randint(0, 255, (2, 6, 32, 32, 3), dtype=torch.uint8),
             "action": torch.rand(2, 6, 2) * 2 - 1, "reward": torch.rand(2, 6),
             "is_first": torch.arange(6).expand(2, 6) == 0}
    loss, metrics, _ = wm.loss(batch)
    assert metrics["loss/objective"] == 0 and wm.scales["objective"] == 0
    torch.testing.assert_close(loss, metrics["loss/reward"] + metrics["loss/kl"])
    loss.backward()
    assert all(p.grad is not None for p in wm.encoder.parameters())  # the encoder learns from reward and KL


# ----------------------------------------------------------------------------------------------- TPC
def test_gaussian_scores_are_pairwise_normal_log_densities():
    g = torch.Generator().manual_seed(1)
    code, mean = torch.randn(5, 4, 3, generator=g), torch.randn(5, 4, 3, generator=g)
    std = torch.rand(5, 4, 3, generator=g) + 0.1
    scores = gaussian_scores(code, mean, std)  # (T, B, B)
    for t, i, j in [(0, 0, 0), (2, 1, 3), (4, 3, 2)]:
        expected = torch.distributions.Normal(mean[t, j], std[t, j]).log_prob(code[t, i]).sum()
        torch.testing.assert_close(scores[t, i, j], expected)


def test_tpc_nce_prefers_matched_sequences_and_is_at_most_log_b():
    g = torch.Generator().manual_seed(2)
    mean = torch.randn(6, 8, 3, generator=g) * 3
    std = torch.full_like(mean, 0.3)
    matched = nce_same_step(gaussian_scores(mean + 0.1 * torch.randn_like(mean), mean, std))
    shuffled = nce_same_step(gaussian_scores(mean[:, torch.randperm(8, generator=g)], mean, std))
    assert matched > shuffled and matched <= math.log(8) + 1e-6
    assert nce_same_step(torch.zeros(3, 5, 5)) == pytest.approx(0.0)  # log-mean-exp: uniform scores give 0


def test_tpc_skips_the_warm_up_steps_and_sees_only_same_step_negatives():
    obs, embed = inputs()
    tpc = TPCObjective(E, D + S, OBS, stoch=S, iid_weight=0, center_weight=0, warm_up=5)
    post, prior = states()
    torch.manual_seed(0)
    base = tpc.loss(obs, embed, post, prior)[0]
    # Priors of the first 5 steps changed: same loss (the noise draws are the same with the same seed).
    changed = RSSMState(prior.mean.clone(), prior.std, prior.stoch, prior.deter)
    changed.mean[:, :5] += 10
    torch.manual_seed(0)
    torch.testing.assert_close(tpc.loss(obs, embed, post, changed)[0], base)
    # A step t >= 5 changed: a different loss.
    changed.mean[:, 6] += 10
    torch.manual_seed(0)
    assert not torch.allclose(tpc.loss(obs, embed, post, changed)[0], base)
    with pytest.raises(ConfigError, match="batch_length"):
        tpc.loss(obs[:, :5], embed[:, :5], post[:, :5], prior[:, :5])


def test_tpc_terms_and_code_head():
    obs, embed = inputs()
    post, prior = states(requires_grad=True)
    tpc = TPCObjective(E, D + S, OBS, stoch=S, code="embed", code_units=8)
    loss, metrics = tpc.loss(obs, embed, post, prior)
    assert set(metrics) == {"objective/nce", "objective/consistency", "objective/iid_nce", "objective/center"}
    expected = -(metrics["objective/nce"] + 0.1 * metrics["objective/consistency"] + metrics["objective/iid_nce"]
                 + 0.01 * metrics["objective/center"])
    torch.testing.assert_close(loss.detach(), expected)
    loss.backward()
    assert embed.grad.abs().sum() > 0 and prior.mean.grad.abs().sum() > 0
    assert post.mean.grad is None  # code=embed: TPC's head on the embedding is the code, not the posterior


# --------------------------------------------------------------------------------------- R2-Dreamer's BT
def test_btrl_r2_form_matches_r2_dreamers_formula():
    torch.manual_seed(0)
    obs, embed = inputs()
    post, prior = states()
    r2 = BarlowTwinsObjective(E, D + S, OBS, form="r2", detach_embed=True, weight=0.05, lambd=5e-4, eps=1e-8)
    assert isinstance(r2.feat_proj, torch.nn.Linear) and r2.feat_proj.bias is None
    assert r2.feat_proj.weight.shape == (E, D + S)
    x1 = r2.feat_proj(post.feat.flatten(0, 1))
    x2 = embed.flatten(0, 1).detach()
    x1n = (x1 - x1.mean(0)) / (x1.std(0) + 1e-8)
    x2n = (x2 - x2.mean(0)) / (x2.std(0) + 1e-8)
    c = x1n.T @ x2n / x1.shape[0]
    off = c - torch.diag(torch.diagonal(c))
    expected = (torch.diagonal(c) - 1).pow(2).sum() + 5e-4 * off.pow(2).sum()
    loss, _ = r2.loss(obs, embed, post, prior)
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert embed.grad is None  # the embedding side is detached


def test_relative_variance_floor_standardises_small_scale_inputs():
    z = torch.randn(4096, 8, generator=torch.Generator().manual_seed(0)) * 2e-3  # per-dim variance 4e-6
    absolute = standardize(z, 1e-5, "absolute").std(0)
    relative = standardize(z, 1e-5, "relative").std(0)
    assert absolute.max() < 0.6  # batch norm's eps dominates: C_ii can never reach 1
    torch.testing.assert_close(relative, torch.ones(8), atol=1e-3, rtol=0)
    big = torch.randn(4096, 8, generator=torch.Generator().manual_seed(1)) * 10
    torch.testing.assert_close(standardize(big, 1e-5, "relative"), standardize(big, 1e-5, "absolute"), atol=1e-4,
                               rtol=0)
    with pytest.raises(ConfigError, match="variance_floor"):
        BarlowTwinsObjective(E, D + S, OBS, variance_floor="none")


# ------------------------------------------------------------------------------- KL balance, free nats
def test_kl_balance_keeps_the_value_and_splits_the_gradient():
    post, prior = states(requires_grad=True)
    from btrl.world_model.rssm import RSSM

    rssm = RSSM(2, E, deter=D, stoch=S, hidden=8)
    plain, kl = rssm.kl_loss(post, prior, 0.0)
    torch.testing.assert_close(plain, gaussian_kl(post, prior).mean())
    grads = {}
    for balance in (None, 0.8):
        for x in (post.mean, prior.mean):
            x.grad = None
        rssm.kl_loss(post, prior, 0.0, balance)[0].backward()
        grads[balance] = (post.mean.grad.clone(), prior.mean.grad.clone())
    torch.testing.assert_close(rssm.kl_loss(post, prior, 0.0, 0.8)[0], plain)
    torch.testing.assert_close(grads[0.8][0], 0.2 * grads[None][0])  # the posterior is pulled with 1 - α
    torch.testing.assert_close(grads[0.8][1], 0.8 * grads[None][1])  # the prior with α
    torch.testing.assert_close(rssm.kl_loss(post, prior, 0.0, "dreamerv3")[0], 1.1 * plain)
    with pytest.raises(ConfigError, match="kl_balance"):
        WorldModel(OBS, 2, lambda **kw: NoObjective(**kw), cnn_depth=4, deter=8, stoch=4, hidden=8, kl_balance=2)


def test_free_nats_modes():
    kl_dims = torch.tensor([[[0.1, 0.1], [2.0, 0.0]]])  # (B=1, T=2, S=2): step KLs 0.2 and 2.0
    assert free_nats_kl(kl_dims, 1.0, "batch") == pytest.approx(1.1)  # max(mean 1.1, 1)
    assert free_nats_kl(kl_dims, 1.0, "step") == pytest.approx((1.0 + 2.0) / 2)  # mean(max(0.2, 1), max(2, 1))
    assert free_nats_kl(kl_dims, 1.0, "dim") == pytest.approx(1.05 + 0.5)  # dim means 1.05, 0.05; floor 0.5 each
    for mode in ("batch", "step", "dim"):
        assert free_nats_kl(kl_dims, 0.0, mode) == pytest.approx(1.1)
    post, prior = states()
    torch.testing.assert_close(gaussian_kl_dims(post, prior).sum(-1), gaussian_kl(post, prior))
    with pytest.raises(ConfigError, match="free_nats_mode"):
        WorldModel(OBS, 2, lambda **kw: NoObjective(**kw), cnn_depth=4, deter=8, stoch=4, hidden=8,
                   free_nats_mode="sequence")


# ------------------------------------------------------------------------------------------ through Hydra
@pytest.mark.parametrize("overrides", [
    ("objective=none",),
    ("objective=tpc",),
    ("objective=btrl_r2",),
    ("objective=cvrl", "objective.target=prior"),
    ("objective=btrl", "objective.target=prior", "model.kl_balance=dreamerv3", "model.free_nats_mode=step"),
])
def test_new_options_compose_and_one_trainer_update_trains_the_model(overrides):
    """Each option composes with experiment=smoke as btrl-train's command line, and one logging Trainer update has
    finite losses and moves the world model and the behaviour; the objective's own networks learn where it has any."""
    from hydra_update import update_once

    agent, logged, changed = update_once(["experiment=smoke", *overrides])
    for key in ("loss/model", "loss/kl", "loss/reward", "loss/objective", "loss/actor", "loss/critic"):
        assert math.isfinite(logged[key]), (key, logged[key])
    assert {"encoder", "rssm", "reward_head", "actor", "critic"} <= changed, changed
    has_networks = any(True for _ in agent.world_model.objective.parameters())
    assert ("objective" in changed) == has_networks


@pytest.mark.slow
def test_the_most_combined_option_trains_end_to_end_through_the_cli(tmp_path):
    """The real btrl-train on the real env: the prior-target BT objective with DreamerV3's KL split per step."""
    from cli import read_metrics, train

    run_dir = tmp_path / "run"
    train("experiment=smoke", "objective=btrl", "objective.target=prior", "model.kl_balance=dreamerv3",
          "model.free_nats_mode=step", f"hydra.run.dir={run_dir}")
    losses = [m["loss/model"] for m in read_metrics(run_dir) if "loss/model" in m]
    assert losses and all(math.isfinite(v) for v in losses)


# ------------------------------------------------------------------------------------------ initialisation
def test_actor_and_critic_get_dreamers_keras_init_by_default():
    from btrl.behavior import ActorCritic

    torch.manual_seed(0)
    keras = ActorCritic(20, 2, actor_units=32, actor_layers=2, critic_units=32, critic_layers=2)
    torch_default = ActorCritic(20, 2, actor_units=32, actor_layers=2, critic_units=32, critic_layers=2,
                                init="torch")
    linears = [m for net in (keras.actor, keras.critic) for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert linears
    for layer in linears:
        fan_out, fan_in = layer.weight.shape
        assert torch.all(layer.bias == 0)
        assert layer.weight.abs().max() <= math.sqrt(6 / (fan_in + fan_out))  # Glorot-uniform's bound
    assert any(m.bias.abs().sum() > 0 for m in torch_default.actor.modules() if isinstance(m, torch.nn.Linear))
    with pytest.raises(ConfigError, match="behavior.init"):
        ActorCritic(20, 2, init="orthogonal")
