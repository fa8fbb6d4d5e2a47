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
