"""benchmarks/critic_probe.py: its real sums against numpy loops, its readings of a tiny agent (on a real run:
tests/test_probe_cli.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import critic_probe  # noqa: E402


def test_discounted_sums_match_loops():
    rng = np.random.default_rng(0)
    reward = rng.uniform(0, 1, 40)
    to_go = critic_probe.discounted_to_go(reward, 0.9)
    for t in (0, 7, 38, 39):
        assert to_go[t] == pytest.approx(sum(0.9 ** k * reward[t + 1 + k] for k in range(39 - t)), rel=1e-12)
    starts = np.array([0, 5, 29])
    expected = [sum(0.9 ** k * reward[t + 1 + k] for k in range(10)) for t in starts]
    np.testing.assert_allclose(critic_probe.real_sums(reward, starts, 10, 0.9), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="fewer than 10 steps ahead"):
        critic_probe.real_sums(reward, np.array([30]), 10, 0.9)


def test_critic_beliefs_restore_the_horizon_and_read_only_a_symlog_critics_distribution():
    """On a tiny agent: the horizon comes back after the probe, and the distribution's mean is reported only
    for symlog bins (symexp bins predict it already)."""
    from btrl.behavior.dreamer_v3 import DreamerV3Behavior

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_behavior import _tiny_agent

    length = 30
    rng = np.random.default_rng(0)
    episode = {"obs": rng.integers(0, 255, (length, 64, 64, 3), dtype=np.uint8),
               "action": rng.uniform(-1, 1, (length, 2)).astype(np.float32),
               "reward": rng.uniform(0, 1, length).astype(np.float32), "is_first": np.eye(1, length, dtype=bool)[0]}
    for twohot in ("symlog", "symexp"):
        agent = _tiny_agent(DreamerV3Behavior, critic_twohot=twohot)
        before = agent.behavior.horizon
        torch.manual_seed(0)
        r = critic_probe.critic_beliefs(agent.world_model, agent.behavior, episode, (4, 7), 10, 3, 2)
        assert agent.behavior.horizon == before and r["starts"] == len(range(0, 20, 3))
        assert ("critic_distribution_mean" in r) == (twohot == "symlog")
        assert {"imagined@4", "imagined@7", "real@7", "lambda_target"} <= set(r)
    with pytest.raises(ValueError, match="--tail"):
        critic_probe.critic_beliefs(agent.world_model, agent.behavior, episode, (4,), 40, 3, 2)
