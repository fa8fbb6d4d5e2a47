"""benchmarks/bench_repr.py's oracle: a world model told to hold the state (state_supervision) holds it.

A synthetic replay of 64 px frames: a bright square moves over noise and the state is its position. With
the reward as noise, nothing but the supervision asks the latent for the position.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from btrl.analysis.probes import alternate_episode_probe, latent_features
from btrl.objectives import NoObjective
from btrl.replay import EpisodeReplay
from btrl.world_model.world_model import WorldModel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_repr  # noqa: E402


def _square_episodes(rng: np.random.Generator, n: int, length: int = 40) -> list[dict]:
    episodes = []
    for _ in range(n):
        xy = np.clip(np.cumsum(rng.normal(0, 4, (length, 2)), 0) + 28, 0, 52).astype(np.float32)  # (L, 2)
        obs = rng.integers(0, 120, (length, 64, 64, 3), dtype=np.uint8)
        for t, (x, y) in enumerate(xy.astype(int)):
            obs[t, y:y + 12, x:x + 12] = 255
        is_first = np.arange(length) == 0
        episodes.append({"obs": obs, "action": rng.uniform(-1, 1, (length, 1)).astype(np.float32),
                         "reward": rng.uniform(0, 1, length).astype(np.float32), "is_first": is_first,
                         "is_terminal": np.zeros(length, bool), "state": xy / 52})
    return episodes


def _state_r2(tmp_path: Path, supervision: float) -> float:
    rng = np.random.default_rng(0)
    replay = EpisodeReplay(tmp_path / f"wm{supervision}", capacity_frames=10**6, seed=0)
    for episode in _square_episodes(rng, 6):
        replay.add_episode(episode)
    torch.manual_seed(0)
    world_model = WorldModel((3, 64, 64), 1, lambda **kw: NoObjective(**kw), cnn_depth=4, deter=16, stoch=8,
                             hidden=16, reward_units=16, reward_layers=1)
    losses = bench_repr.train_world_model(world_model, replay, 150, 8, 8, 3e-3, 1e-5, 100.0, "float32", 0,
                                          state_supervision=supervision)
    assert np.isfinite(losses).all()
    probe = _square_episodes(np.random.default_rng(1), 6)
    feats = latent_features(world_model, probe, horizons=())["posterior"]
    return alternate_episode_probe(feats, [ep["state"] for ep in probe])["r2_mean"]


def test_state_supervision_is_parsed_out_of_a_variant_and_checked():
    assert bench_repr.split_state_supervision(["objective=none", "state_supervision=0.5", "seed=1"]) == (
        0.5, ["objective=none", "seed=1"])
    assert bench_repr.split_state_supervision(["objective=btrl"]) == (0.0, ["objective=btrl"])
    with pytest.raises(ValueError, match=">= 0"):
        bench_repr.split_state_supervision(["state_supervision=-1"])


def test_jobs_zero_means_in_this_process_and_a_negative_count_is_refused(capsys):
    assert bench_repr.parse_args(["--jobs", "0", "--quick"]).jobs == 0
    with pytest.raises(SystemExit):
        bench_repr.parse_args(["--jobs", "-1"])
    assert "--jobs must be >= 0" in capsys.readouterr().err


def test_the_oracle_latent_holds_the_state_that_an_unsupervised_one_does_not(tmp_path):
    oracle, control = _state_r2(tmp_path, 10.0), _state_r2(tmp_path, 0.0)
    print(f"oracle {oracle:.3f}, control {control:.3f}")
    assert oracle > 0.6 and oracle > control + 0.2
