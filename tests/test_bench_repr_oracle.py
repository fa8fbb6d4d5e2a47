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


class _Stop(Exception):
    pass


@pytest.mark.parametrize("supervision", [0.0, 1.0])
def test_a_run_stopped_after_a_checkpoint_and_resumed_makes_the_updates_of_an_unstopped_run(tmp_path, supervision):
    """--checkpoint-every: killed after update 5 with a checkpoint at 4, a fresh process's call (new model, new
    replay) continues from update 4 and ends with the losses, weights and caller state of a run never stopped."""
    def fresh() -> tuple[WorldModel, EpisodeReplay]:
        replay = EpisodeReplay(tmp_path / "wm", capacity_frames=10**6, seed=3)
        if not replay.total_episodes:
            for episode in _square_episodes(np.random.default_rng(0), 3):
                replay.add_episode(episode)
        else:
            replay.load()
        torch.manual_seed(3)
        model = WorldModel((3, 64, 64), 1, lambda **kw: NoObjective(**kw), cnn_depth=4, deter=16, stoch=8,
                           hidden=16, reward_units=16, reward_layers=1)
        return model, replay

    def train(on_update=None, checkpoint=None, extra=None, terms=None) -> tuple[WorldModel, list[float]]:
        model, replay = fresh()
        losses = bench_repr.train_world_model(model, replay, 8, 4, 8, 3e-3, 1e-5, 100.0, "float32", 3,
                                              state_supervision=supervision, on_update=on_update,
                                              checkpoint=checkpoint, checkpoint_every=2, extra=extra, terms=terms)
        return model, list(losses)

    whole_terms: list[dict] = []
    whole, whole_losses = train(terms=whole_terms)
    # every update's loss terms; without the oracle's head the model loss is the sum of the scaled terms
    assert len(whole_terms) == 8 and {"loss/objective", "loss/reward", "loss/kl", "loss/model"} <= whole_terms[0].keys()
    if not supervision:
        assert [t["loss/model"] for t in whole_terms] == pytest.approx(whole_losses, rel=1e-6)
    checkpoint = tmp_path / "ckpt" / "run.pt"
    seen: dict = {"probed": []}

    def stop_after_five(n: int, losses: list[float]) -> None:
        seen["probed"].append(n)  # the caller's own state, saved with each checkpoint
        if n == 5:
            raise _Stop

    with pytest.raises(_Stop):
        train(stop_after_five, checkpoint, seen, [])
    assert checkpoint.exists() and not checkpoint.with_suffix(".tmp").exists()
    assert torch.load(checkpoint, weights_only=False)["losses"] == pytest.approx(whole_losses[:4], abs=0)
    resumed_state: dict = {}
    resumed_terms: list[dict] = []
    resumed, resumed_losses = train(lambda n, losses: resumed_state["probed"].append(n), checkpoint, resumed_state,
                                    resumed_terms)
    assert resumed_losses == whole_losses  # bit for bit: the same batches and the same steps
    assert resumed_terms == whole_terms  # updates 1-4 from the checkpoint, 5-8 made again
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    assert resumed_state["probed"] == [1, 2, 3, 4, 5, 6, 7, 8]  # the saved calls 1-4, then 5-8 after the resume


def test_checkpoint_every_is_checked_and_names_the_run(tmp_path):
    args = bench_repr.parse_args(["--quick", "--cache", str(tmp_path)])
    assert args.checkpoint_every == 250
    with pytest.raises(SystemExit):
        bench_repr.parse_args(["--checkpoint-every", "-1"])
    job = ("none", ["objective=none"], "cartpole_swingup", "none", 0, "data", [("random", "data")], args)
    other = ("none", ["objective=none"], "cartpole_swingup", "none", 1, "data", [("random", "data")], args)
    path = bench_repr.checkpoint_path(job)
    assert path.parent == tmp_path / "checkpoints" and path.name.startswith("none_cartpole_swingup_none_s0_")
    assert path != bench_repr.checkpoint_path(other)  # another seed, another run
    assert path == bench_repr.checkpoint_path(job)
