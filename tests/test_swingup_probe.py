"""benchmarks/swingup_probe.py: the scripted swing-up swings up, and the probe reads a real run's beliefs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from btrl.envs import make_env
from cli import train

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


@pytest.mark.slow
def test_probe_of_a_cartpole_smoke_run(tmp_path):
    run_dir = tmp_path / "run"
    train("experiment=smoke", "task=cartpole_swingup", "trainer.steps=200", f"hydra.run.dir={run_dir}")
    report = swingup_probe.main([str(run_dir), "--episodes", "1"])
    assert json.loads((run_dir / "swingup_probe.json").read_text()) == json.loads(json.dumps(report))
    assert report["env_step"] == 200 and set(report["results"]) == {"agent", "swingup"}
    for (result,) in report["results"].values():
        assert result["seed"] == 0 and 0 <= result["upright_share"] <= 1 and result["reward_mae"] >= 0
        assert all(np.isfinite(result[k]) for k in ("return", "predicted_return", "open_loop_real",
                                                       "open_loop_predicted", "value_other"))
    # The scripted episode is the policy's, whatever the agent: its return is that of playing it directly.
    env = make_env(task="cartpole_swingup", background="builtin", split="eval", seed=0, episode_length=100)
    _, info = env.reset(seed=0)
    total, done = 0.0, False
    while not done:
        _, reward, terminated, truncated, info = env.step(swingup_probe.swingup_action(info["observation"]))
        total, done = total + reward, terminated or truncated
    env.close()
    assert report["results"]["swingup"][0]["return"] == pytest.approx(total, rel=1e-5)
    # 50 agent steps: 51 - 15 open-loop starts, each a 15-step sum of rewards in [0, 1].
    assert 0 <= report["results"]["swingup"][0]["open_loop_real"] <= 15


def test_bad_run_directories_are_refused(tmp_path):
    with pytest.raises(SystemExit):
        swingup_probe.main([str(tmp_path / "missing")])
    with pytest.raises(SystemExit):
        swingup_probe.main([str(tmp_path), "--episodes", "0"])
