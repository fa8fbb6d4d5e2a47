"""Coloured exploration noise (btrl/noise.py): its spectrum, its per-env episodes, what the Collector does with it."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from btrl.behavior import ActorCritic, DreamerV3Behavior
from btrl.errors import ConfigError
from btrl.noise import ColoredNoise, colored_noise
from test_fast_path import A, _CountingEnv, tiny_agent


@pytest.mark.parametrize("beta, lag1", [(0.0, 0.0), (1.0, 0.74), (2.0, 0.975)])
@pytest.mark.parametrize("length", [500, 501])
def test_unit_variance_and_the_spectrum_of_its_colour(beta, lag1, length):
    x = colored_noise(beta, (2000,), length, np.random.default_rng(0))  # (2000, length)
    assert x.shape == (2000, length) and x.dtype == np.float32
    assert x.var() == pytest.approx(1.0, abs=0.03)
    assert np.mean(x[:, 1:] * x[:, :-1]) == pytest.approx(lag1, abs=0.04)
    freqs = np.fft.rfftfreq(length)[1:-1]
    power = (np.abs(np.fft.rfft(x, axis=-1)) ** 2).mean(0)[1:-1]
    assert np.polyfit(np.log(freqs), np.log(power), 1)[0] == pytest.approx(-beta, abs=0.05)


def test_bad_colours_and_lengths_are_refused():
    with pytest.raises(ConfigError, match="β"):
        colored_noise(-1.0, (1,), 10, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="at least 2"):
        colored_noise(1.0, (1,), 1, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="noise_color"):
        tiny_agent("btrl", noise_color=3.0)


def test_each_env_gets_a_new_sequence_per_episode_and_resumes_exactly():
    noise = ColoredNoise(num_envs=2, dim=3, beta=1.0, length=8, seed=0)
    first = noise._buffer.copy()  # (2, 3, 8)
    draws = np.stack([noise.sample() for _ in range(5)], 1)  # (2, 5, 3)
    np.testing.assert_array_equal(draws, first[:, :, :5].transpose(0, 2, 1))
    noise.reset(np.array([True, False]))  # env 0 starts an episode: a fresh sequence from its first step
    step = noise.sample()
    np.testing.assert_array_equal(step[1], first[1, :, 5])
    assert not np.allclose(step[0], first[0, :, 0]) and np.array_equal(step[0], noise._buffer[0, :, 0])
    saved = noise.state_dict()
    ahead = [noise.sample() for _ in range(6)]  # env 1 runs past its 8 steps into a new sequence
    resumed = ColoredNoise(num_envs=2, dim=3, beta=1.0, length=8, seed=123)
    resumed.load_state_dict(saved)
    np.testing.assert_array_equal(np.stack(ahead), np.stack([resumed.sample() for _ in range(6)]))


@pytest.mark.parametrize("make", [
    lambda f: ActorCritic(f, A, actor_units=16, actor_layers=2, critic_units=16, critic_layers=2),
    lambda f: DreamerV3Behavior(f, A, actor_units=16, actor_layers=2, critic_units=16, critic_layers=2, bins=11),
], ids=["dreamer_v1", "dreamer_v3"])
def test_given_draws_an_exploring_action_is_their_function(make):
    torch.manual_seed(0)
    behavior = make(8)
    feat = torch.randn(4, 8)
    draws = torch.randn(4, 2 * A)
    first = behavior.act(feat, explore=True, noise=0.3, draws=draws)
    assert torch.equal(first, behavior.act(feat, explore=True, noise=0.3, draws=draws))
    assert not torch.equal(first, behavior.act(feat, explore=True, noise=0.3, draws=-draws))
    # Zero draws: the policy's own mean, the evaluation action.
    zero = behavior.act(feat, explore=True, noise=0.3, draws=torch.zeros(4, 2 * A))
    torch.testing.assert_close(zero, behavior.act(feat, explore=False, noise=0.3).clamp(-1, 1))


def _lag1(actions: np.ndarray) -> float:
    x = actions - actions.mean()
    return float((x[1:] * x[:-1]).mean() / x.var())


def test_the_collector_explores_with_the_agents_noise_colour():
    from btrl.collect import Collector, vector_env

    lag1 = {}
    for color in (0.0, 1.0):
        envs = vector_env([functools.partial(_CountingEnv, 200)] * 2, asynchronous=False)
        collector = Collector(envs, tiny_agent("btrl", noise_color=color), seed=0)
        assert (collector.noise is None) == (color == 0)
        episodes = []
        while len(episodes) < 2:
            episodes += collector.step()
        collector.close()
        lag1[color] = np.mean([_lag1(ep["action"][1:, 0]) for ep in episodes])
    # Dreamer v1's broad initial policy (std 5) makes an action ~ sign of its draw: white draws flip it every
    # step, pink ones hold it for a while.
    assert abs(lag1[0.0]) < 0.15 and lag1[1.0] > 0.4


def test_a_checkpoint_carries_the_noise_so_a_resumed_run_draws_the_same():
    import types

    from btrl.trainer import Trainer

    trainer = Trainer(device="cpu")
    trainer.agent = tiny_agent("btrl", noise_color=1.0)
    trainer.optimizers = trainer.agent.configure_optimizers()
    noise = ColoredNoise(num_envs=1, dim=2 * A, beta=1.0, length=16, seed=0)
    trainer.collector = types.SimpleNamespace(rng=np.random.default_rng(0), noise=noise)
    trainer.replay = types.SimpleNamespace(sampling_state=np.random.default_rng(0).bit_generator.state, next_index=0)
    for _ in range(5):
        noise.sample()
    state = trainer.state_dict()
    ahead = np.stack([noise.sample() for _ in range(20)])
    trainer.collector.noise = ColoredNoise(num_envs=1, dim=2 * A, beta=1.0, length=16, seed=99)  # a fresh process
    trainer.load_state_dict(state)
    np.testing.assert_array_equal(ahead, np.stack([trainer.collector.noise.sample() for _ in range(20)]))
    trainer.collector.noise = None  # white noise: nothing saved
    assert trainer.state_dict()["rng"]["noise"] is None
    del state["rng"]["noise"]  # a checkpoint from before coloured noise still loads
    trainer.collector.noise = noise
    trainer.load_state_dict(state)
