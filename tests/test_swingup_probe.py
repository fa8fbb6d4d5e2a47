"""benchmarks/swingup_probe.py: the scripted swing-up swings up, and the probe reads a real run's beliefs."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from btrl.envs import make_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import swingup_probe  # noqa: E402


def test_the_scripted_swingup_scores_far_above_the_plateau():
    env = make_env(task="cartpole_swingup", background="none", split="eval", seed=0)
    _, info = env.reset(seed=0)
    total, done, upright = 0.0, False, 0
    while not done:
        _, reward, terminated, truncated, info = env.step(swingup_action := swingup_probe.swingup_action(
            info["observation"]))
        assert swingup_action.shape == (1,) and abs(swingup_action[0]) <= 1
        total, done = total + reward, terminated or truncated
        upright += info["observation"][1] > swingup_probe.UPRIGHT_COS
    env.close()
    assert total > 500 and upright > 250  # of 500 agent steps; the plateau's constant action scores ≈ 74


def test_bad_run_directories_are_refused(tmp_path):
    with pytest.raises(SystemExit):
        swingup_probe.main([str(tmp_path / "missing")])
    with pytest.raises(SystemExit):
        swingup_probe.main([str(tmp_path), "--episodes", "0"])


def test_beliefs_report_where_a_dreamer_v3_actors_pre_tanh_mean_sits():
    """μ = 3 everywhere: every percentile 3.0 and every step at the bound (tanh 3 = 0.995); v1 gets no such keys."""
    import types

    import numpy as np
    import torch

    from btrl.behavior.dreamer_v3 import DreamerV3Behavior

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_behavior import _tiny_agent

    length = 20
    rng = np.random.default_rng(0)
    episode = {"obs": rng.integers(0, 255, (length, 64, 64, 3), dtype=np.uint8),
               "action": rng.uniform(-1, 1, (length, 2)).astype(np.float32),
               "reward": rng.uniform(0, 1, length).astype(np.float32),
               "is_first": np.eye(1, length, dtype=bool)[0],
               "state": np.tile(np.array([0.0, -1.0, 0.0, 0.0, 0.0], np.float32), (length, 1))}
    agent = _tiny_agent(DreamerV3Behavior)
    last = agent.behavior.actor.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[:2] = 3.0
    report = swingup_probe.beliefs(types.SimpleNamespace(agent=agent), episode)
    assert report["pre_tanh_mean_percentiles"] == pytest.approx({"p5": 3.0, "p25": 3.0, "p50": 3.0, "p75": 3.0,
                                                                 "p95": 3.0})
    assert report["saturated_share"] == 1.0 and report["upright_share"] == 0.0
    assert "pre_tanh_mean_percentiles" not in swingup_probe.beliefs(types.SimpleNamespace(agent=_tiny_agent()),
                                                                    episode)
