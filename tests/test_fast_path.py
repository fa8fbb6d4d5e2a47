"""The fast update computes what the plain one does: same losses and gradients on the same batch and weights."""

from __future__ import annotations

import functools
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from btrl.agent import Agent
from btrl.behavior import ActorCritic
from btrl.objectives import BarlowTwinsObjective, InfoNCEObjective, ReconstructionObjective
from btrl.world_model import WorldModel
from btrl.world_model.fast import MaybeCompiled

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import plain_update  # noqa: E402

OBJECTIVES = {
    "dreamer": lambda **kw: ReconstructionObjective(**kw, depth=4),
    "cvrl": lambda **kw: InfoNCEObjective(**kw, dim=16, feat_units=16, embed_units=16),
    "btrl": lambda **kw: BarlowTwinsObjective(**kw, proj_dim=32, proj_units=16),
}
B, T, SIZE, A = 3, 6, 32, 2


def tiny_agent(objective: str, **agent_kwargs) -> Agent:
    """Tiny sizes, fixed weights."""
    torch.manual_seed(0)
    wm = WorldModel((SIZE, SIZE, 3), A, OBJECTIVES[objective], cnn_depth=4, deter=16, stoch=6, hidden=16,
                    reward_units=16, reward_layers=1)
    behavior = ActorCritic(wm.feat_dim, A, horizon=4, actor_units=16, actor_layers=2, critic_units=16,
                           critic_layers=2)
    return Agent(wm, behavior, **agent_kwargs)


def batch() -> dict[str, torch.Tensor]:
    """A replay-shaped batch with an episode start in the middle of one sequence."""
    g = torch.Generator().manual_seed(1)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 3] = True
    return {"obs": torch.randint(0, 256, (B, T, SIZE, SIZE, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(B, T, A, generator=g) * 2 - 1, "reward": torch.rand(B, T, generator=g),
            "is_first": is_first}


def losses_and_grads(agent: torch.nn.Module, losses_fn, data, seed: int = 2, precision: str = "32"):
    """Losses (name -> float) and the gradient of their sum (param name -> tensor), from RNG state `seed`."""
    torch.manual_seed(seed)
    agent.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        losses = losses_fn(agent, data)
    torch.stack([v.float() for v in losses.values()]).sum().backward()
    grads = {n: p.grad.clone() for n, p in agent.named_parameters() if p.grad is not None}
    return {k: v.item() for k, v in losses.items()}, grads


def fast_losses(agent, data):
    return agent.training_step(data)[0]


def assert_same(fast, plain, rtol: float, atol: float) -> None:
    (fast_l, fast_g), (plain_l, plain_g) = fast, plain
    assert fast_l.keys() == plain_l.keys() == {"model", "actor", "critic"}
    for k in plain_l:
        assert fast_l[k] == pytest.approx(plain_l[k], rel=rtol, abs=atol), k
    assert fast_g.keys() == plain_g.keys()
    for name in plain_g:
        torch.testing.assert_close(fast_g[name], plain_g[name], rtol=rtol, atol=atol, msg=name)


@pytest.mark.parametrize("objective", sorted(OBJECTIVES))
def test_fast_losses_equal_plain_float32(objective: str) -> None:
    agent = tiny_agent(objective)
    data = batch()
    plain = losses_and_grads(plain_update.plain_copy(agent), plain_update.plain_losses, data)
    assert_same(losses_and_grads(agent, fast_losses, data), plain, rtol=1e-4, atol=1e-5)
    # A different RNG state samples different states: the comparison above is not vacuous.
    other = losses_and_grads(agent, fast_losses, data, seed=3)[0]
    assert other["actor"] != pytest.approx(plain[0]["actor"], rel=1e-4)


@pytest.mark.parametrize("objective", sorted(OBJECTIVES))
def test_bf16_losses_close_to_float32(objective: str) -> None:
    """bf16 autocast (trainer.precision=bf16): losses within 5 % (relative) of the float32 plain update."""
    agent = tiny_agent(objective)
    data = batch()
    plain_l, _ = losses_and_grads(plain_update.plain_copy(agent), plain_update.plain_losses, data)
    fast_l, _ = losses_and_grads(agent, fast_losses, data, precision="bf16")
    for k in plain_l:
        # bf16 keeps 8 mantissa bits; the actor loss (a mean of returns near 0 at these sizes) needs the abs part.
        assert fast_l[k] == pytest.approx(plain_l[k], rel=5e-2, abs=1e-2), k


@pytest.mark.slow  # compiling takes one to two minutes on two cores
def test_compiled_steps_equal_plain() -> None:
    """torch.compile of the filter and imagination steps (the noise is drawn outside them) changes nothing."""
    agent = tiny_agent("btrl", compile=True)
    data = batch()
    plain = losses_and_grads(plain_update.plain_copy(agent), plain_update.plain_losses, data)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would make this test vacuous
        fast = losses_and_grads(agent, fast_losses, data)
    assert agent.world_model.rssm._filter.enabled and agent.behavior._step.enabled
    assert_same(fast, plain, rtol=1e-4, atol=1e-5)


def test_failed_compile_warns_once_and_runs_eagerly() -> None:
    step = MaybeCompiled(lambda x: x + 1, enabled=True, mode="no-such-mode", name="test step")
    with pytest.warns(RuntimeWarning, match="test step"):
        assert step(torch.ones(2)).tolist() == [2.0, 2.0]
    assert not step.enabled
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert step(torch.zeros(1)).tolist() == [1.0]


class _CountingEnv(gymnasium.Env):
    """Episodes of `length` steps; obs = the step count in every pixel, reward = the action's first entry."""

    observation_space = gymnasium.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (A,), np.float32)

    def __init__(self, length: int) -> None:
        self.length, self.t = length, 0

    def _obs(self) -> np.ndarray:
        return np.full((SIZE, SIZE, 3), self.t, np.uint8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(action[0]), False, self.t == self.length, {}


def test_collector_returns_episodes_in_replay_format() -> None:
    from btrl.collect import Collector, vector_env

    lengths = (3, 5)
    envs = vector_env([functools.partial(_CountingEnv, n) for n in lengths], asynchronous=False)
    collector = Collector(envs, tiny_agent("btrl"), seed=0)
    episodes = []
    for step in range(10):
        episodes += collector.step(random_action=step < 4)
    collector.close()
    # env 0 finishes at steps 3, 6, 9 and env 1 at steps 5, 10.
    assert sorted(len(ep["reward"]) - 1 for ep in episodes) == [3, 3, 3, 5, 5]
    for ep in episodes:
        steps = len(ep["reward"])
        assert ep["obs"].dtype == np.uint8 and ep["obs"].shape == (steps, SIZE, SIZE, 3)
        assert ep["action"].dtype == np.float32 and ep["action"].shape == (steps, A)
        assert ep["reward"].dtype == np.float32 and ep["is_first"].dtype == bool and ep["is_terminal"].dtype == bool
        np.testing.assert_array_equal(ep["obs"][:, 0, 0, 0], np.arange(steps))  # the final obs included
        assert not ep["action"][0].any() and ep["reward"][0] == 0
        np.testing.assert_array_equal(ep["reward"][1:], ep["action"][1:, 0])  # action t led to obs/reward t
        assert ep["is_first"].tolist() == [True] + [False] * (steps - 1) and not ep["is_terminal"].any()
        assert (np.abs(ep["action"]) <= 1).all()


def test_agent_adam_is_fused_and_steps_like_the_default_adam():
    fast, plain = tiny_agent("btrl"), tiny_agent("btrl")
    fast_specs, plain_specs = fast.configure_optimizers(), plain_update.plain_optimizers(plain)
    assert all(s.optimizer.defaults["fused"] for s in fast_specs.values())
    assert not any(s.optimizer.defaults["fused"] for s in plain_specs.values())
    # The fused CPU kernel reads a gradient with the parameter's strides (channels_last convolution weights
    # here); autograd's layout contract gives every gradient its parameter's strides, as backward shows.
    losses_and_grads(fast, lambda a, b: a.training_step(b)[0], batch())
    assert all(p.grad.stride() == p.stride() for p in fast.parameters() if p.grad is not None)
    torch.manual_seed(0)
    for _ in range(3):  # the same gradients into both: Adam's moments matter from the second step on
        grads = [torch.randn_like(p) for p in fast.parameters()]
        for agent, specs in ((fast, fast_specs), (plain, plain_specs)):
            for p, grad in zip(agent.parameters(), grads):
                p.grad = grad.clone()
            for spec in specs.values():
                spec.optimizer.step()
    for (name, p), q in zip(fast.named_parameters(), plain.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7, msg=name)
    start = tiny_agent("btrl").parameters()
    assert all(not torch.equal(p, q) for p, q in zip(fast.parameters(), start))  # every weight moved
