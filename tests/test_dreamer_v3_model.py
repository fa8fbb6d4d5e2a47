"""DreamerV3's world model (model=dreamer_v3*): categorical latents, their KL and straight-through samples, the
uniform mix, the LayerNorm GRU, the two-hot reward head, the v3 objectives (reconstruction, TPC), what the
probes read, every objective × behaviour through Hydra, and one real run: trained, resumed, probed, restored."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.distributions import Categorical, kl_divergence

from btrl.errors import ConfigError
from btrl.networks import LayerNormGRUCell, NormConvDecoder, TwoHotHead
from btrl.objectives.base import NoObjective
from btrl.world_model.categorical import (CategoricalRSSM, CategoricalState, straight_through_sample,
                                          unimix_logits)
from btrl.world_model.dreamer_v3 import DreamerV3WorldModel
from cli import python, train
from hydra_update import synthetic_batch, update_once

L, C, D = 4, 4, 16  # latents, classes, deter: model=dreamer_v3_tiny's sizes
OBJECTIVES = ("dreamer", "cvrl", "btrl", "btrl_r2", "tpc", "none")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """One intra-op thread (as the CLI runs use): on a busy 2-core machine a second thread only waits."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _state(raw: torch.Tensor, unimix: float = 0.01) -> CategoricalState:
    """A CategoricalState (..., L, C) from raw logits: unimix'd log-probs, the mode as sample, zero deter."""
    logits = unimix_logits(raw, unimix)
    stoch = straight_through_sample(logits, torch.zeros_like(logits)).flatten(-2)
    return CategoricalState(logits, stoch, raw.new_zeros(*raw.shape[:-2], D))


def _rssm(action_dim: int = 2, embed_dim: int = 12, **kwargs) -> CategoricalRSSM:
    torch.manual_seed(0)
    return CategoricalRSSM(action_dim, embed_dim, deter=D, stoch=L, classes=C, hidden=16, **kwargs)


def _tiny_world_model(objective=NoObjective, **kwargs) -> DreamerV3WorldModel:
    """model=dreamer_v3_tiny's sizes, built directly."""
    torch.manual_seed(0)
    sizes = dict(cnn_depth=4, deter=D, stoch=L, classes=C, hidden=16, reward_units=16, reward_layers=1,
                 reward_bins=15)
    return DreamerV3WorldModel((3, 64, 64), 2, objective, **{**sizes, **kwargs})


# ------------------------------------------------------------------------------------------ KL
def test_categorical_kl_equals_torch_distributions_summed_over_latents():
    """kl_dims is KL(q || p) per latent (torch's Categorical KL), kl its sum over the latents."""
    g = torch.Generator().manual_seed(0)
    post, prior = (_state(3 * torch.randn(2, 5, L, C, generator=g)) for _ in range(2))  # (B, T, L, C)
    expected = kl_divergence(Categorical(logits=post.logits), Categorical(logits=prior.logits))  # (B, T, L)
    torch.testing.assert_close(post.kl_dims(prior), expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(post.kl(prior), expected.sum(-1), rtol=1e-5, atol=1e-6)
    assert (post.kl(post).abs() < 1e-6).all()  # KL of a distribution with itself
    # entropy is torch's too, summed over latents
    torch.testing.assert_close(post.entropy(), Categorical(logits=post.logits).entropy().sum(-1), rtol=1e-5, atol=1e-6)


def _kl_pair():
    """Raw post / prior logits (B, T, L, C) (leaves, requires_grad) whose per-step KLs straddle 1 nat: the prior
    is the posterior plus noise of a size growing along T."""
    g = torch.Generator().manual_seed(3)
    raw_post = 1.5 * torch.randn(4, 6, L, C, generator=g)
    spread = torch.linspace(0.2, 2.0, 6).view(1, 6, 1, 1)
    raw_prior = raw_post + spread * torch.randn(4, 6, L, C, generator=g)
    return raw_post.requires_grad_(), raw_prior.requires_grad_()


def test_kl_loss_free_nat_per_step_and_its_dyn_rep_values():
    """dreamerv3_2023 / mode step / free_nats 1: 0.5 · mean_t max(1, KL_t) + 0.1 · mean_t max(1, KL_t), and the
    second value is the plain mean KL."""
    raw_post, raw_prior = _kl_pair()
    post, prior = _state(raw_post), _state(raw_prior)
    kl_t = post.kl(prior).detach()  # (B, T)
    assert (kl_t < 1).any() and (kl_t > 1).any(), kl_t  # both sides of the free nat are exercised
    loss, mean_kl = _rssm().kl_loss(post, prior, free_nats=1.0, balance="dreamerv3_2023", mode="step")
    clamped = kl_t.clamp(min=1.0).mean()
    torch.testing.assert_close(loss, 0.5 * clamped + 0.1 * clamped)
    torch.testing.assert_close(mean_kl, kl_t.mean())
    # Not the batch-mean clamp: max(1, mean KL) is a different number here.
    assert abs(loss.item() - 0.6 * max(1.0, kl_t.mean().item())) > 1e-3


def test_kl_loss_dyn_part_moves_only_the_prior_and_rep_only_the_posterior():
    """The gradient w.r.t. the raw prior logits is dyn's alone (0.5 · free(KL(sg(q) || p))), w.r.t. the raw
    posterior logits rep's alone (0.1 · free(KL(q || sg(p)))); a balance of 1 (dyn only) / 0 (rep only) leaves
    the other side without gradient."""
    rssm = _rssm()

    def grads(balance, manual=None):
        raw_post, raw_prior = _kl_pair()
        post, prior = _state(raw_post), _state(raw_prior)
        if manual is None:
            loss, _ = rssm.kl_loss(post, prior, 1.0, balance, "step")
        else:
            loss = manual(post, prior)
        g_post, g_prior = torch.autograd.grad(loss, (raw_post, raw_prior), allow_unused=True)
        zeros = torch.zeros_like(raw_post)
        return (zeros if g_post is None else g_post), (zeros if g_prior is None else g_prior)

    g_post, g_prior = grads("dreamerv3_2023")
    _, dyn_prior = grads(None, lambda q, p: 0.5 * q.detach().kl(p).clamp(min=1.0).mean())
    rep_post, _ = grads(None, lambda q, p: 0.1 * q.kl(p.detach()).clamp(min=1.0).mean())
    torch.testing.assert_close(g_prior, dyn_prior)
    torch.testing.assert_close(g_post, rep_post)
    assert g_prior.abs().sum() > 0 and g_post.abs().sum() > 0
    dyn_only_post, dyn_only_prior = grads(1.0)  # (dyn, rep) = (1, 0)
    rep_only_post, rep_only_prior = grads(0.0)  # (0, 1)
    assert torch.count_nonzero(dyn_only_post) == 0 and torch.count_nonzero(dyn_only_prior) > 0
    assert torch.count_nonzero(rep_only_prior) == 0 and torch.count_nonzero(rep_only_post) > 0
    torch.testing.assert_close(dyn_only_prior, g_prior / 0.5)  # the same direction, only dyn's weight differs


# ------------------------------------------------------------------------------------------ samples, unimix
def test_straight_through_sample_is_the_gumbel_argmax_with_the_probabilities_gradient():
    """Forward: one-hot of argmax(logits + gumbel) (exactly: see the next test);
    backward: d Σ w·sample / d logits = d Σ w·softmax(logits) / d logits."""
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(64, L, C, generator=g).requires_grad_()
    gumbel = -torch.log(-torch.log(torch.rand(64, L, C, generator=g)))
    weights = torch.randn(64, L, C, generator=g)
    sample = straight_through_sample(logits, gumbel)  # (64, L, C)
    expected = F.one_hot((logits + gumbel).argmax(-1), C).float()
    assert torch.equal(sample, expected)
    assert not torch.equal(expected.argmax(-1), logits.argmax(-1))  # the draw matters (else gumbel is unused)
    (grad_sample,) = torch.autograd.grad((weights * sample).sum(), logits)
    (grad_probs,) = torch.autograd.grad((weights * logits.softmax(-1)).sum(), logits)
    torch.testing.assert_close(grad_sample, grad_probs, rtol=1e-6, atol=1e-7)
    assert grad_sample.abs().sum() > 0


def test_straight_through_sample_forward_is_exactly_one_hot():
    """The docstring's promise: the forward value is exactly one-hot (every entry exactly 0 or 1)."""
    logits = torch.randn(1000, L, 8, generator=torch.Generator().manual_seed(0))
    sample = straight_through_sample(logits, torch.zeros_like(logits))
    assert torch.equal(sample, F.one_hot(logits.argmax(-1), 8).float())


@pytest.mark.parametrize("classes", [4, 32])
def test_unimix_floors_every_class_at_its_share_of_one_percent(classes):
    """Probabilities of unimix_logits(raw, 0.01) stay >= 0.01 / C even for extreme raw logits, and sum to 1."""
    raw = torch.full((3, L, classes), -1e4)
    raw[..., 0] = 1e4  # all mass on class 0 before the mix
    raw[1] = torch.linspace(-100, 100, classes)
    raw[2] = 0.0  # uniform
    probs = unimix_logits(raw, 0.01).exp()  # (3, L, C)
    assert probs.min() >= 0.01 / classes - 1e-7
    torch.testing.assert_close(probs.sum(-1), torch.ones(3, L))
    torch.testing.assert_close(probs[0, :, 1:], torch.full((L, classes - 1), 0.01 / classes))
    torch.testing.assert_close(probs[0, :, 0], torch.full((L,), 0.99 + 0.01 / classes))
    torch.testing.assert_close(probs[2], torch.full((L, classes), 1 / classes))
    assert unimix_logits(raw, 0.0).exp()[0, :, 1:].max() < 1e-30  # the floor is the mix's, not softmax's


# ------------------------------------------------------------------------------------------ reward head, GRU
def test_the_two_hot_reward_head_starts_at_zero_and_learns_a_constant_reward():
    """The zero output layer predicts exactly 0 at first; trained on 3.7 through the world model's reward_loss
    (Adam, 300 steps) it predicts 3.7 within 1%."""
    wm = _tiny_world_model()
    assert isinstance(wm.reward_head, TwoHotHead) and wm.reward_head.twohot == "symlog"
    feat = torch.randn(4, 8, wm.feat_dim, generator=torch.Generator().manual_seed(0))  # (B, T, F)
    assert torch.equal(wm.reward(feat), torch.zeros(4, 8))
    target = torch.full((4, 8), 3.7)
    optimizer = torch.optim.Adam(wm.reward_head.parameters(), lr=1e-2)
    for _ in range(300):
        loss, _ = wm.reward_loss(feat, target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    pred = wm.reward(feat).detach()
    assert ((pred - 3.7).abs() / 3.7).max() < 0.01, pred


def test_layer_norm_gru_update_gate_is_biased_by_minus_one():
    """All-zero weights normalise every gate to 0: h' = σ(-1)·tanh(0) + (1 - σ(-1))·h, keeping 73% of h; with
    LayerNorm shifts (r, c, u) per gate (DreamerV3's order reset, cand, update) h' = σ(u-1)·tanh(σ(r)·c) +
    (1-σ(u-1))·h."""
    cell = LayerNormGRUCell(3, 5)
    x, h = torch.randn(2, 3), torch.randn(2, 5)
    with torch.no_grad():
        cell.linear.weight.zero_()
    keep = 1 - torch.sigmoid(torch.tensor(-1.0))
    assert abs(keep.item() - 0.7311) < 1e-4
    torch.testing.assert_close(cell(x, h), keep * h)
    r, c, u = 0.3, -2.0, 1.5
    with torch.no_grad():
        cell.norm.bias.copy_(torch.tensor([r] * 5 + [c] * 5 + [u] * 5))
    update = torch.sigmoid(torch.tensor(u - 1.0))
    cand = torch.tanh(torch.sigmoid(torch.tensor(r)) * c)
    torch.testing.assert_close(cell(x, h), update * cand + (1 - update) * h)


# ------------------------------------------------------------------------------------------ the filter
def _sequence(rssm: CategoricalRSSM, B: int = 3, T: int = 7):
    g = torch.Generator().manual_seed(5)
    embed = torch.randn(B, T, rssm.embed_dim, generator=g)
    action = torch.rand(B, T, rssm.action_dim, generator=g) * 2 - 1
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    return embed, action, is_first


def test_observe_without_sampling_is_deterministic_and_follows_the_mode():
    """sample=False: the same states under any RNG state, each sample the one-hot mode of its own logits;
    sample=True draws (so the check above could fail)."""
    rssm = _rssm()
    embed, action, is_first = _sequence(rssm)
    torch.manual_seed(1)
    post, prior = rssm.observe(embed, action, is_first, sample=False)
    torch.manual_seed(2)
    post2, prior2 = rssm.observe(embed, action, is_first, sample=False)
    for a, b in ((post, post2), (prior, prior2)):
        assert torch.equal(a.stoch, b.stoch) and torch.equal(a.deter, b.deter) and torch.equal(a.logits, b.logits)
        torch.testing.assert_close(a.stoch, a.mode().stoch, rtol=0, atol=2e-7)  # (B, T, L·C)
        assert a.stoch.shape == (3, 7, L * C)
    sampled = [rssm.observe(embed, action, is_first)[0].stoch for _ in range(2)]
    assert not torch.equal(sampled[0], sampled[1])


def test_an_episode_start_restarts_from_the_learned_initial_state():
    """Where is_first, the prior is the one of `initial()` with a zero action, whatever came before: the same
    as a fresh filter of the rest of the sequence, and as prior_step from initial() by hand."""
    rssm = _rssm()
    with torch.no_grad():
        rssm.init_deter.copy_(torch.randn(D))  # a learned (non-zero) start, so zeros would not pass
    embed, action, is_first = _sequence(rssm)
    is_first[:, 3] = True
    post, prior = rssm.observe(embed, action, is_first, sample=False)  # (B, T, ...)
    start = rssm.initial(3)
    torch.testing.assert_close(start.deter, torch.tanh(rssm.init_deter).expand(3, D))
    by_hand = rssm.prior_step(start.stoch, start.deter, torch.zeros(3, 2), rssm.noise_like(start.stoch, False))
    torch.testing.assert_close(prior[:, 3].logits, by_hand.logits)
    torch.testing.assert_close(prior[:, 3].deter, by_hand.deter)
    # From any previous state (here: an unrelated one), the filter of steps 3.. is the same.
    other = rssm.observe(embed.flip(0), action.flip(0), is_first, sample=False)[0][:, -1]
    assert not torch.allclose(other.deter, post[:, 2].deter)
    for state in (None, other):
        post_rest, prior_rest = rssm.observe(embed[:, 3:], action[:, 3:], is_first[:, 3:], state, sample=False)
        torch.testing.assert_close(prior_rest.deter, prior[:, 3:].deter)
        torch.testing.assert_close(post_rest.logits, post[:, 3:].logits)
    # The step before the start did depend on the earlier steps (the reset is what makes them equal).
    torch.testing.assert_close(rssm.observe(embed, action, is_first, sample=False)[1].deter, prior.deter)
    assert not torch.allclose(prior[:, 2].deter, by_hand.deter)


# ------------------------------------------------------------------------------------------ probes
def test_probe_features_of_a_v3_model_are_deter_and_class_probabilities():
    """latent_features of model=dreamer_v3: width deter + L·C, each latent's part a probability vector (sums to
    1, strictly between 0 and 1: not the one-hot sample), deter the deterministic filter's."""
    from btrl.analysis.probes import latent_features

    wm = _tiny_world_model().eval()
    rng = np.random.default_rng(0)
    length = 9
    episode = {"obs": rng.integers(0, 255, (length, 64, 64, 3), dtype=np.uint8),
               "action": rng.uniform(-1, 1, (length, 2)).astype(np.float32),
               "is_first": np.eye(1, length, dtype=bool)[0]}
    feats = latent_features(wm, [episode], horizons=(1,))
    for key, rows in (("posterior", length), ("prior@1", length - 1)):
        (x,) = feats[key]  # (rows, D + L·C)
        assert x.shape == (rows, D + L * C), (key, x.shape)
        probs = x[:, D:].reshape(rows, L, C)
        np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-5)
        assert probs.min() > 0 and probs.max() < 1, key  # unimix: never one-hot
    with torch.no_grad():
        embed = wm.encode(torch.as_tensor(episode["obs"])[None])
        post, _ = wm.rssm.observe(embed, torch.as_tensor(episode["action"])[None],
                                  torch.as_tensor(episode["is_first"])[None], sample=False)
    np.testing.assert_allclose(feats["posterior"][0][:, :D], post.deter[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(feats["posterior"][0][:, D:], post.probs[0].flatten(-2).numpy(), atol=1e-6)


# ------------------------------------------------------------------------------------------ v3 objectives
def _states(rssm: CategoricalRSSM, B: int = 4, T: int = 8):
    embed, action, is_first = _sequence(rssm, B, T)
    return embed, *rssm.observe(embed, action, is_first)


def test_tpc_on_categorical_latents_is_finite_and_trains_the_posterior():
    """TPC's categorical terms: a finite loss whose gradient reaches the posterior (and prior) logits' layers."""
    from btrl.objectives import TPCObjective

    rssm = _rssm()
    embed, post, prior = _states(rssm)
    tpc = TPCObjective(rssm.embed_dim, rssm.feat_dim, (3, 64, 64), warm_up=5, networks="v3")
    obs = torch.zeros(4, 8, 3, 64, 64)
    loss, metrics = tpc.loss(obs, embed, post, prior)
    assert torch.isfinite(loss) and {"objective/nce", "objective/consistency", "objective/iid_nce",
                                     "objective/center"} <= set(metrics)
    assert all(torch.isfinite(v) for v in metrics.values())
    loss.backward()
    for layer in (rssm.post_head, rssm.prior_head):
        assert layer.weight.grad is not None and layer.weight.grad.abs().sum() > 0


def test_tpc_code_embed_is_refused_with_categorical_latents():
    """objective=tpc objective.code=embed model=dreamer_v3_tiny: ConfigError by the first update at the latest."""
    from btrl.config_checks import check_overrides
    from btrl.restore import build_agent

    cfg = check_overrides(["experiment=smoke", "model=dreamer_v3_tiny", "objective=tpc", "objective.code=embed"])
    with pytest.raises(ConfigError, match="code=embed"):
        agent = build_agent(cfg, action_dim=2)
        agent.training_step(synthetic_batch(cfg.trainer.batch_size, cfg.trainer.batch_length))


def test_v3_reconstruction_is_the_summed_squared_error():
    """networks=v3: a NormConvDecoder and loss = Σ_{C,H,W} (obs - decoder(feat))², mean over (B, T)."""
    from btrl.objectives import ReconstructionObjective

    rssm = _rssm()
    embed, post, prior = _states(rssm, 2, 3)
    objective = ReconstructionObjective(rssm.embed_dim, rssm.feat_dim, (3, 64, 64), networks="v3", depth=4)
    assert isinstance(objective.decoder, NormConvDecoder)
    obs = torch.rand(2, 3, 3, 64, 64, generator=torch.Generator().manual_seed(0)) - 0.5  # (B, T, C, H, W)
    loss, metrics = objective.loss(obs, embed, post, prior)
    with torch.no_grad():
        mean = objective.decode(post.feat)  # (B, T, C, H, W)
        manual = sum(((obs[b, t] - mean[b, t]) ** 2).sum() for b in range(2) for t in range(3)) / 6
    torch.testing.assert_close(loss.detach(), manual, rtol=1e-5, atol=0)
    torch.testing.assert_close(metrics["objective/mse"], manual / (3 * 64 * 64), rtol=1e-5, atol=0)


# ------------------------------------------------------------------------------------------ Hydra × update
@pytest.mark.parametrize("behavior", ["dreamer_v1", "dreamer_v3"])
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_every_objective_and_behaviour_updates_a_v3_model(objective, behavior):
    """experiment=smoke model=dreamer_v3_tiny composes through Hydra for every objective × behaviour, and one
    Trainer update (a logging one: diagnostics included) has finite losses and changes the world model, the actor
    and the critic."""
    agent, logged, changed = update_once(["experiment=smoke", "model=dreamer_v3_tiny", f"objective={objective}",
                                          f"behavior={behavior}"])
    wm = agent.world_model
    assert isinstance(wm, DreamerV3WorldModel) and isinstance(wm.rssm, CategoricalRSSM)
    assert (wm.rssm.latents, wm.rssm.classes, wm.rssm.deter_dim) == (L, C, D)
    assert wm.objective.networks == "v3"
    if objective == "dreamer":
        assert isinstance(wm.objective.decoder, NormConvDecoder)
    for key in ("loss/model", "loss/kl", "loss/reward", "loss/objective", "loss/actor", "loss/critic"):
        assert np.isfinite(logged[key]), (key, logged[key])
    assert {"encoder", "rssm", "reward_head", "actor", "critic"} <= changed, changed
    # The objective's own networks (decoder, projectors) learn too; tpc (code=posterior) and none have none.
    has_networks = any(True for _ in wm.objective.parameters())
    assert has_networks == (objective not in ("tpc", "none")) and ("objective" in changed) == has_networks


# ------------------------------------------------------------------------------------------ one real run
RUN = ("experiment=smoke", "model=dreamer_v3_tiny", "objective=btrl_r2", "behavior=dreamer_v3",
       "background=none", "callbacks.log_video=null")


@pytest.fixture(scope="module")
def v3_run(tmp_path_factory):
    """btrl-train with model=dreamer_v3_tiny to 200 env steps, then resumed to 300: (run dir, first counters)."""
    from btrl.callbacks import load_checkpoint

    run_dir = tmp_path_factory.mktemp("v3") / "run"
    train(*RUN, "trainer.steps=200", f"hydra.run.dir={run_dir}")
    first = load_checkpoint(run_dir)["counters"]
    train(*RUN, f"resume={run_dir}", "trainer.steps=300")
    return run_dir, first


@pytest.mark.slow
def test_a_v3_run_resumes_where_it_stopped(v3_run):
    from btrl.callbacks import load_checkpoint
    from cli import read_metrics

    run_dir, first = v3_run
    assert (first["env_step"], first["update_step"]) == (200, 4)
    final = load_checkpoint(run_dir)["counters"]
    assert (final["env_step"], final["update_step"], final["episodes"]) == (300, 6, 3)
    returns = [m["step"] for m in read_metrics(run_dir) if "train/return" in m]
    assert returns == sorted(set(returns)) and max(returns) == 300, returns


@pytest.mark.slow
def test_btrl_probe_scores_the_state_of_a_v3_run(v3_run):
    run_dir, _ = v3_run
    proc = python("-m", "btrl.probe", run_dir, "--episodes", "2", "--policies", "random", "--horizons", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((run_dir / "probe.json").read_text())
    assert report["env_step"] == 300 and report["task"] == "cheetah_run"
    results = report["results"]["random"]
    assert {"state", "state@1", "reward"} <= set(results)
    for target in ("state", "state@1"):
        r2 = results[target]["r2"]
        assert len(r2) == 17 and all(v is not None and np.isfinite(v) for v in r2), (target, r2)  # cheetah's state
        assert np.isfinite(results[target]["r2_mean"])
    assert results["state"]["n_test"] == 2 * 51 and results["state@1"]["n_test"] == 2 * 50


@pytest.mark.slow
def test_restore_run_rebuilds_the_v3_agent_with_its_checkpoint(v3_run):
    from btrl.callbacks import load_checkpoint
    from btrl.restore import restore_run

    run_dir, _ = v3_run
    restored = restore_run(run_dir)
    wm = restored.agent.world_model
    assert isinstance(wm, DreamerV3WorldModel) and isinstance(wm.rssm, CategoricalRSSM)
    episode = np.load(next((run_dir / "episodes").glob("*.npz")))
    assert wm.action_dim == wm.rssm.action_dim == episode["action"].shape[1] == 6  # cheetah_run's
    assert restored.env_step == 300 and not restored.agent.training
    saved = load_checkpoint(run_dir)["agent"]
    state = restored.agent.state_dict()
    assert set(state) == set(saved)
    for name, value in saved.items():
        assert torch.equal(state[name], value), name


# ------------------------------------------------------------------------------------------ episode starts when acting
def test_a_single_filter_step_restarts_an_episode_from_the_learned_start():
    """obs_step(is_first): the env that starts an episode filters from initial() with a zero previous action,
    whatever its previous state; the other env keeps its own."""
    rssm = _rssm()
    with torch.no_grad():
        rssm.init_deter.normal_()
    prev = CategoricalState(torch.randn(2, L, C), torch.rand(2, L * C), torch.randn(2, D))
    embed, action = torch.randn(2, 12), torch.randn(2, 2)
    _, prior = rssm.obs_step(prev, action, embed, is_first=torch.tensor([True, False]))
    start = rssm.initial(2)
    zero = torch.zeros(1, L, C)
    expected_first = rssm.prior_step(start.stoch[:1], start.deter[:1], torch.zeros(1, 2), zero)
    expected_other = rssm.prior_step(prev.stoch[1:], prev.deter[1:], action[1:], zero)
    torch.testing.assert_close(prior.deter[:1], expected_first.deter)  # deter does not depend on the draw
    torch.testing.assert_close(prior.deter[1:], expected_other.deter)


def test_the_collector_puts_a_finished_env_back_in_the_learned_start():
    """Two envs, the first one's episode ends: its latent and previous action become the agent's initial state
    (the learned start, not zeros), the second env's stay as they were."""
    from btrl.agent import Agent
    from btrl.behavior import DreamerV3Behavior
    from btrl.collect import Collector

    world_model = _tiny_world_model()
    with torch.no_grad():
        world_model.rssm.init_deter.normal_()
    behavior = DreamerV3Behavior(world_model.feat_dim, 2, actor_units=8, actor_layers=1, critic_units=8,
                                 critic_layers=1, bins=15)
    agent = Agent(world_model, behavior)
    collector = Collector.__new__(Collector)  # only the state bookkeeping, no envs
    collector.agent, collector.device, collector.num_envs = agent, torch.device("cpu"), 2
    old = CategoricalState(torch.randn(2, L, C), torch.rand(2, L * C), torch.randn(2, D))
    old_action = torch.randn(2, 2)
    collector._state = (old, old_action)
    collector._reset_state(np.array([True, False]))
    latent, action = collector._state
    start, zeros = agent.initial_state(2, torch.device("cpu"))
    assert not torch.equal(start.deter, torch.zeros_like(start.deter))  # a learned start, not zeros
    for name in ("logits", "stoch", "deter"):
        torch.testing.assert_close(getattr(latent, name)[0], getattr(start, name)[0])
        torch.testing.assert_close(getattr(latent, name)[1], getattr(old, name)[1])
    torch.testing.assert_close(action, torch.stack([zeros[0], old_action[1]]))
    assert not latent.deter.requires_grad  # the acting state carries no autograd graph


def test_no_unimix_keeps_the_kl_and_entropy_finite():
    """unimix=0 uses the raw log-probabilities: a class at probability ~e^-120 must not turn KL or entropy nan."""
    raw = torch.tensor([[[0.0, -120.0, 0.0, 0.0]] * L])  # (1, L, C)
    q, p = _state(raw, unimix=0.0), _state(torch.zeros(1, L, C), unimix=0.0)
    assert torch.isfinite(q.kl(p)).all() and torch.isfinite(q.entropy()).all()
    torch.testing.assert_close(q.kl(p), torch.full((1,), L * (np.log(4) - np.log(3))), rtol=1e-5, atol=1e-5)


def test_the_reward_head_prediction_from_logits_is_its_forward():
    head = TwoHotHead(8, 16, 1, 15, "symlog")
    with torch.no_grad():
        head.net[-1].weight.normal_()
    feat = torch.randn(5, 8)
    torch.testing.assert_close(head.predict(head.logits(feat)), head(feat))
