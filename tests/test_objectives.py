"""Objectives: the Barlow Twins and InfoNCE formulas by numbers, gradients, and learning on real frames."""

from __future__ import annotations

import functools
import math
import os

import numpy as np
import pytest
import torch

from btrl.errors import ConfigError
from btrl.objectives import (
    BarlowTwinsObjective,
    InfoNCEObjective,
    ReconstructionObjective,
    barlow_twins_loss,
    info_nce_loss,
)
from btrl.world_model import WorldModel


def _states(feat: torch.Tensor, stoch: int = 3):
    """(post, prior) whose posterior feature is `feat` (deter ⊕ stoch, stoch = its last `stoch` dims)."""
    from btrl.world_model.rssm import RSSMState

    deter, z = feat[..., :-stoch], feat[..., -stoch:]
    post = RSSMState(z, torch.ones_like(z), z, deter)
    prior = RSSMState(0.5 * z, 2 * torch.ones_like(z), 0.5 * z.detach() + 1, deter)
    return post, prior


def hadamard(n: int) -> torch.Tensor:
    """Sylvester Hadamard matrix (n a power of two): orthogonal ±1 columns."""
    h = torch.ones(1, 1)
    while h.shape[0] < n:
        h = torch.cat([torch.cat([h, h], 1), torch.cat([h, -h], 1)], 0)
    return h


# ---------------------------------------------------------------- Barlow Twins formula

def test_barlow_zero_for_identical_decorrelated_inputs() -> None:
    z = hadamard(16)[:, 1:]  # drop the all-ones column: every column has mean 0, std 1, and they are orthogonal
    loss, on, off = barlow_twins_loss(z, z.clone(), lambd=0.5)
    assert loss < 1e-4 and on < 1e-4 and off < 1e-8


def test_barlow_equals_hand_computed_value() -> None:
    a = np.array([[1.0, 2.0, 0.5], [2.0, 0.0, 1.0], [0.0, 1.0, 3.0], [4.0, 3.0, 1.5], [1.5, -1.0, 0.0]])
    b = np.array([[0.5, 1.0, 2.0], [1.0, 1.0, 0.0], [3.0, 0.0, 1.0], [2.0, 2.5, 1.0], [0.0, -2.0, 0.5]])
    eps, lambd = 1e-5, 0.3
    za = (a - a.mean(0)) / np.sqrt(a.var(0) + eps)
    zb = (b - b.mean(0)) / np.sqrt(b.var(0) + eps)
    c = np.einsum("ni,nj->ij", za, zb) / len(a)
    on = sum((1 - c[i, i]) ** 2 for i in range(3))
    off = sum(c[i, j] ** 2 for i in range(3) for j in range(3) if i != j)
    loss, on_t, off_t = barlow_twins_loss(torch.tensor(a), torch.tensor(b), lambd)
    np.testing.assert_allclose([loss.item(), on_t.item(), off_t.item()], [on + lambd * off, on, off], rtol=1e-6)


def test_barlow_off_diagonal_grows_with_correlation_and_scales_by_lambda() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4096, 2, generator=g)
    offs = []
    for rho in (0.0, 0.4, 0.8):
        # z_b's second dim becomes correlated with z_a's first: C_01 ≈ rho.
        z_b = torch.stack([x[:, 0], rho * x[:, 0] + math.sqrt(1 - rho**2) * x[:, 1]], 1)
        offs.append(barlow_twins_loss(x, z_b, lambd=1.0)[2].item())
    assert offs[0] < offs[1] < offs[2]
    assert offs[2] == pytest.approx(0.8**2, abs=0.05)
    for lambd in (0.01, 0.5, 2.0):
        loss, on, off = barlow_twins_loss(x, z_b, lambd)
        torch.testing.assert_close(loss, on + lambd * off)


def test_barlow_objective_gradients_reach_both_projectors_and_detach_option() -> None:
    torch.manual_seed(0)
    obs = torch.zeros(2, 5, 3, 32, 32)
    embed = torch.randn(2, 5, 12, requires_grad=True)
    feat = torch.randn(2, 5, 7, requires_grad=True)
    objective = BarlowTwinsObjective(12, 7, (3, 32, 32), proj_dim=16, proj_units=8)
    loss, metrics = objective.loss(obs, embed, *_states(feat))
    loss.backward()
    for proj in (objective.embed_proj, objective.feat_proj):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in proj.parameters())
    assert embed.grad.abs().sum() > 0 and feat.grad.abs().sum() > 0
    assert set(metrics) == {"objective/on_diag", "objective/off_diag"} and objective.weight == 0.001

    embed.grad = None
    detached = BarlowTwinsObjective(12, 7, (3, 32, 32), proj_dim=16, proj_units=8, detach_embed=True)
    detached.loss(obs, embed, *_states(feat))[0].backward()
    assert embed.grad is None  # the encoder side gets no gradient...
    assert detached.embed_proj[0].weight.grad is not None  # ...but its projector still learns

    normalized = BarlowTwinsObjective(12, 7, (3, 32, 32), proj_dim=16, proj_units=8, normalize=True)
    normalized.load_state_dict(objective.state_dict())
    torch.testing.assert_close(normalized.loss(obs, embed, *_states(feat))[0],
                               objective.loss(obs, embed, *_states(feat))[0] / 16)


def test_barlow_image_only_when_recording() -> None:
    objective = BarlowTwinsObjective(4, 4, (3, 32, 32), proj_dim=8, proj_units=8)
    args = (torch.zeros(2, 3, 3, 32, 32), torch.randn(2, 3, 4), *_states(torch.randn(2, 3, 4)))
    objective.loss(*args)
    assert objective.images() == {}
    with objective.recording():
        objective.loss(*args)
    image = objective.images()["image/objective/cross_correlation"]
    # 8 dims x zoom 4, a gap column and a 3-column colour bar of the same zoom: (3, 32, 32 + 4 + 12)
    assert image.shape == (3, 32, 48) and image.min() >= 0 and image.max() <= 1


@pytest.mark.parametrize("kwargs", [{"weight": -1.0}, {"lambd": -0.1}, {"proj_dim": 0}])
def test_barlow_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        BarlowTwinsObjective(4, 4, (3, 32, 32), **kwargs)


# ---------------------------------------------------------------- InfoNCE formula

def test_info_nce_constant_scores_give_log_n() -> None:
    assert info_nce_loss(torch.full((10, 10), 3.7)).item() == pytest.approx(math.log(10))


def test_info_nce_matched_lower_than_shuffled_and_equals_cross_entropy() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 16, generator=g)
    y = x + 0.1 * torch.randn(64, 16, generator=g)
    matched = info_nce_loss(x @ y.T)
    shuffled = info_nce_loss(x @ y[torch.randperm(64, generator=g)].T)
    assert matched < shuffled
    scores = torch.randn(8, 8, generator=g)
    torch.testing.assert_close(info_nce_loss(scores), torch.nn.functional.cross_entropy(scores, torch.arange(8)))


# ---------------------------------------------------------------- learning on real frames

@pytest.fixture(scope="module")
def real_batch() -> dict[str, torch.Tensor]:
    """2 sequences x 8 steps of 32 px cartpole-swingup frames, replay layout.

    Random actions of random sign held for a few steps (action repeat 8) swing the pole visibly; uniform
    noise actions barely move it, and near-identical frames would make the contrastive tests meaningless.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    suite = pytest.importorskip("dm_control.suite")
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    rng = np.random.default_rng(0)
    obs, actions, rewards = [], [], []
    for _ in range(2):
        env.reset()
        o, a, r = [env.physics.render(32, 32, camera_id=0)], [np.zeros(1)], [0.0]
        sign = 1.0
        for t in range(7):
            sign = -sign if t % 3 == 0 else sign
            action = sign * rng.uniform(0.5, 1.0, size=1)
            for _ in range(8):
                step = env.step(action)
            o.append(env.physics.render(32, 32, camera_id=0))
            a.append(action)
            r.append(step.reward)
        obs.append(np.stack(o))
        actions.append(np.stack(a))
        rewards.append(np.array(r))
    is_first = torch.zeros(2, 8, dtype=torch.bool)
    is_first[:, 0] = True
    return {"obs": torch.from_numpy(np.stack(obs)), "action": torch.tensor(np.stack(actions), dtype=torch.float32),
            "reward": torch.tensor(np.stack(rewards), dtype=torch.float32), "is_first": is_first}


OBJECTIVES = {
    "dreamer": functools.partial(ReconstructionObjective, depth=8),
    "cvrl": functools.partial(InfoNCEObjective, dim=16, feat_units=16, embed_units=16),
    # weight 1 here so the test measures the objective's own learning, not the reward and KL terms
    "btrl": functools.partial(BarlowTwinsObjective, weight=1.0, proj_dim=32, proj_units=32),
}


STEPS = 60


@pytest.mark.parametrize("name", sorted(OBJECTIVES))
def test_objective_loss_goes_down_on_real_frames(name: str, real_batch: dict[str, torch.Tensor]) -> None:
    assert real_batch["obs"].dtype == torch.uint8 and real_batch["obs"].float().std() > 5  # real, varied pixels
    torch.manual_seed(0)
    model = WorldModel((32, 32, 3), 1, OBJECTIVES[name], cnn_depth=8, deter=16, stoch=8, hidden=16,
                       reward_units=16, reward_layers=1)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(STEPS):
        loss, metrics, _ = model.loss(real_batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append(metrics["loss/objective"].item())
    # Compare the reducible part: the pixel NLL has a constant floor of 0.5·log(2π) per pixel.
    floor = 0.5 * math.log(2 * math.pi) * 3 * 32 * 32 if name == "dreamer" else 0.0
    assert np.mean(history[-3:]) - floor < 0.85 * (history[0] - floor), history
    assert np.isfinite(history).all()
