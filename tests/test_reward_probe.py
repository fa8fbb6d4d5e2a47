"""benchmarks/reward_probe.py: does the reward head learn, per objective, on a replay of episodes?

Two synthetic replays of 64 px frames with the same pictures: in one the reward is the frame's brightness
(learnable from the pixels), in the other it is noise drawn apart from the frames (nothing to learn).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from btrl.replay import EpisodeReplay

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reward_probe  # noqa: E402


def _replay(directory: Path, learnable: bool, episodes: int = 6, length: int = 41) -> Path:
    rng = np.random.default_rng(0)
    replay = EpisodeReplay(directory)
    for _ in range(episodes):
        level = rng.uniform(0, 1, length).astype(np.float32)  # (L,)
        obs = level[:, None, None, None] * 255 + rng.normal(0, 10, (length, 64, 64, 3))  # (L, 64, 64, 3)
        reward = level.copy() if learnable else rng.uniform(0, 1, length).astype(np.float32)
        reward[0] = 0.0
        is_first = np.zeros(length, bool)
        is_first[0] = True
        replay.add_episode({"obs": np.clip(obs, 0, 255).astype(np.uint8),
                            "action": rng.uniform(-1, 1, (length, 1)).astype(np.float32), "reward": reward,
                            "is_first": is_first, "is_terminal": np.zeros(length, bool)})
    return directory


def _probe(episodes: Path, *extra: str) -> list[dict]:
    return reward_probe.main([str(episodes), "--size", "tiny", "--batch", "8", "--length", "8", "--every", "50",
                              "--threads", "1", "--threshold", "0.9", *extra])


def test_a_learnable_reward_is_learned_and_noise_is_not(tmp_path):
    out = tmp_path / "probe.json"
    (learned,) = _probe(_replay(tmp_path / "bright", learnable=True), "--objectives", "none", "--updates", "400",
                        "--json", str(out))
    assert learned["learned_at"] is not None and 0 < learned["learned_at"] <= 400
    assert learned["best_ratio"] < 0.9
    history = learned["history"]
    assert [h["update"] for h in history] == list(range(0, 401, 50))
    assert history[0]["ratio"] > 1.0  # the fresh model is worse than the batch mean
    first = next(h for h in history if h["ratio"] < 0.9)
    assert first["update"] == learned["learned_at"]
    # The held-out batches are fixed: the batch-mean error is the same at every reading.
    assert len({round(h["batch_mean_mae"], 9) for h in history}) == 1
    saved = json.loads(out.read_text())
    assert saved["results"][0]["learned_at"] == learned["learned_at"] and saved["meta"]["threshold"] == 0.9

    (noise,) = _probe(_replay(tmp_path / "noise", learnable=False), "--objectives", "none", "--updates", "200")
    assert noise["learned_at"] is None and noise["best_ratio"] > 0.95


def test_every_objective_and_model_setting_builds(tmp_path):
    episodes = _replay(tmp_path / "bright", learnable=True, episodes=2)
    results = _probe(episodes, "--objectives", *reward_probe.OBJECTIVES, "--updates", "2", "--every", "1",
                     "--model", "kl_balance=0.8", "--model", "free_nats_mode=dim")
    assert [r["objective"] for r in results] == reward_probe.OBJECTIVES
    assert {"btrl", "btrl_r2", "cvrl", "dreamer", "none", "tpc"} <= set(reward_probe.OBJECTIVES)
    for r in results:
        assert len(r["history"]) == 3 and all(np.isfinite(h["held_out_mae"]) for h in r["history"])
    # Every objective trains on the same batches: the same objective twice gives the same history.
    twice = _probe(episodes, "--objectives", "none", "none", "--updates", "4", "--every", "2")
    untimed = [[{k: v for k, v in h.items() if k != "seconds"} for h in r["history"]] for r in twice]
    assert untimed[0] == untimed[1] and untimed[0][-1]["train_mae"] != untimed[0][0]["train_mae"]


def test_bad_input_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        _probe(tmp_path / "empty", "--updates", "1")
    with pytest.raises(SystemExit):  # one episode: nothing left to train on once it is held out
        _probe(_replay(tmp_path / "one", learnable=True, episodes=1), "--updates", "1")
    episodes = _replay(tmp_path / "short", learnable=True, episodes=2, length=5)
    with pytest.raises(SystemExit):
        _probe(episodes, "--updates", "1")  # no episode is 8 steps long
    with pytest.raises(SystemExit):
        _probe(episodes, "--length", "4", "--held-out-every", "1")
    with pytest.raises(SystemExit):
        _probe(episodes, "--length", "4", "--model", "kl_balance")


@pytest.mark.parametrize("count, held_out", [(11, {4, 9}), (3, {2})])
def test_the_eval_batches_come_from_episodes_it_never_trains_on(tmp_path, monkeypatch, count, held_out):
    """Every 5th episode is held out (the newest, with fewer than 5); training draws only from the others."""
    directory = _replay(tmp_path / "marked", learnable=True, episodes=count)
    for i, path in enumerate(sorted(directory.glob("*.npz"))):  # each episode's actions carry its index
        with np.load(path) as data:
            episode = dict(data)
        episode["action"][:] = i
        np.savez(path, **episode)
    seen = {}

    def capture(objective, replay, eval_batches, args, action_dim, image):
        seen["eval"] = {int(a) for b in eval_batches for a in b["action"].flatten()}
        seen["train"] = {int(a) for _ in range(200) for a in replay.sample(8, 8)["action"].flatten()}
        return {"objective": objective, "learned_at": None, "best_ratio": 1.0, "final_ratio": 1.0, "seconds": 0}

    monkeypatch.setattr(reward_probe, "probe_objective", capture)
    _probe(directory, "--objectives", "none", "--updates", "1")
    assert seen["eval"] == held_out
    assert seen["train"] == set(range(count)) - held_out
