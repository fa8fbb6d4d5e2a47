"""The linear probe on synthetic data, and the latent features it reads from a world model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from btrl.analysis.probes import (action_control, action_history, alternate_episode_probe, episode_folds,
                                  latent_features, linear_probe)


def _episodes(rng: np.random.Generator, n: int, length: int, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Targets (N, dims) as per-episode random walks, and the episode id of every row."""
    y = np.concatenate([np.cumsum(rng.normal(size=(length, dims)), 0) for _ in range(n)])
    return y, np.repeat(np.arange(n), length)


def test_features_that_contain_the_targets_give_r2_near_one():
    rng = np.random.default_rng(0)
    y_train, groups = _episodes(rng, 8, 100, 3)
    y_test, _ = _episodes(rng, 4, 100, 3)
    mix = rng.normal(size=(3, 3))

    def features(y):  # the targets linearly mixed, a little noise, and 40 pure-noise dims
        return np.hstack([y @ mix + 0.05 * rng.normal(size=y.shape), rng.normal(size=(len(y), 40))])

    result = linear_probe(features(y_train), y_train, features(y_test), y_test, train_groups=groups)
    assert result["r2_mean"] > 0.95
    assert all(v > 0.95 for v in result["r2"])
    assert result["skipped"] == [] and result["n_train"] == 800 and result["n_test"] == 400


def test_independent_noise_features_give_r2_near_zero_on_held_out_episodes():
    rng = np.random.default_rng(1)
    y_train = rng.normal(size=(1000, 2))
    y_test = rng.normal(size=(500, 2))
    result = linear_probe(rng.normal(size=(1000, 30)), y_train, rng.normal(size=(500, 30)), y_test,
                          train_groups=np.repeat(np.arange(10), 100))
    assert result["r2_mean"] <= 0.05
    assert max(result["r2"]) <= 0.05


def test_r2_is_negative_when_worse_than_the_test_mean_and_constant_targets_are_skipped():
    rng = np.random.default_rng(2)
    x_train = rng.normal(size=(400, 1))
    x_test = rng.normal(size=(200, 1))
    # Trained on y = x, tested where y = -x: anti-correlated predictions.
    y_train = np.hstack([x_train, np.ones((400, 1))])
    y_test = np.hstack([-x_test, np.full((200, 1), 3.0)])
    result = linear_probe(x_train, y_train, x_test, y_test, train_groups=np.repeat(np.arange(4), 100))
    assert result["r2"][0] < -1.0
    assert result["skipped"] == [1] and result["r2"][1] is None
    assert result["r2_mean"] == pytest.approx(result["r2"][0])


def test_cross_validation_folds_never_split_an_episode():
    groups = np.repeat(np.arange(7), 30)
    folds = episode_folds(groups)
    assert len(folds) == 5
    for train, val in folds:
        assert not set(groups[train]) & set(groups[val])
    assert sorted(np.concatenate([val for _, val in folds])) == list(range(len(groups)))
    assert episode_folds(np.zeros(10)) is None


def test_frame_level_features_of_one_episode_do_not_help_on_another():
    # Features that identify the episode (an offset per episode) and targets with a per-episode offset too:
    # the probe fitted on training episodes cannot use that on new episodes, so R² stays low.
    rng = np.random.default_rng(3)

    def data(n):
        offsets = rng.normal(size=n)
        x = np.repeat(offsets, 50)[:, None] + 0.01 * rng.normal(size=(50 * n, 1))
        y = np.repeat(rng.normal(size=n), 50)[:, None] + 0.1 * rng.normal(size=(50 * n, 1))
        return x, y, np.repeat(np.arange(n), 50)

    x_train, y_train, groups = data(10)
    x_test, y_test, _ = data(10)
    assert linear_probe(x_train, y_train, x_test, y_test, train_groups=groups)["r2_mean"] < 0.2


def test_latent_features_align_the_open_loop_prior_with_its_target_step():
    from btrl.objectives import InfoNCEObjective
    from btrl.world_model.world_model import WorldModel

    torch.manual_seed(0)
    wm = WorldModel((3, 64, 64), 2, lambda **kw: InfoNCEObjective(**kw), cnn_depth=4, deter=16, stoch=8,
                    hidden=16, reward_units=16, reward_layers=1)
    rng = np.random.default_rng(0)
    length = 20
    ep = {"obs": rng.integers(0, 255, (length, 64, 64, 3), dtype=np.uint8),
          "action": rng.uniform(-1, 1, (length, 2)).astype(np.float32),
          "is_first": np.arange(length) == 0}
    feats = latent_features(wm, [ep], horizons=(1, 3))
    assert feats["posterior"][0].shape == (length, 24)
    assert feats["prior@1"][0].shape == (length - 1, 24) and feats["prior@3"][0].shape == (length - 3, 24)
    # prior@k at step t equals k mean-path prior steps from the posterior at t - k.
    with torch.no_grad():
        obs = torch.as_tensor(ep["obs"])[None]
        post, _ = wm.rssm.observe(wm.encode(obs), torch.as_tensor(ep["action"])[None],
                                  torch.as_tensor(ep["is_first"])[None], sample=False)
        t = 10
        from btrl.world_model.rssm import RSSMState
        state = post[:, t - 3]
        state = RSSMState(state.mean, state.std, state.mean, state.deter)
        for j in range(t - 2, t + 1):
            state = wm.rssm.img_step(state, torch.as_tensor(ep["action"])[None, j])
            state = RSSMState(state.mean, state.std, state.mean, state.deter)
    np.testing.assert_allclose(feats["prior@3"][0][t - 3], state.feat[0].numpy(), rtol=1e-5, atol=1e-6)
    # Mean-path filtering: the features are the same on a second call.
    np.testing.assert_array_equal(latent_features(wm, [ep], horizons=())["posterior"][0], feats["posterior"][0])


def test_features_constant_in_training_do_not_blow_up_the_test_score():
    # Ten features read the 2-d target; twenty, most of them (so the median std is one of theirs), sit (nearly)
    # still on the training set and move on the test set, like categorical probabilities at the unimix floor
    # that wake up on new footage.
    rng = np.random.default_rng(0)
    mix = rng.normal(size=(2, 10))

    def features(y: np.ndarray, still_std: float) -> np.ndarray:
        informative = y @ mix + rng.normal(size=(len(y), 10))
        return np.concatenate([informative, 1e-3 + still_std * rng.normal(size=(len(y), 20))], axis=1)

    y_train, y_test = rng.normal(size=(800, 2)), rng.normal(size=(400, 2))
    x_train, x_test = features(y_train, 1e-6), features(y_test, 0.05)
    groups = np.repeat(np.arange(8), 100)
    with_still = linear_probe(x_train, y_train, x_test, y_test, train_groups=groups)["r2_mean"]
    informative_only = linear_probe(x_train[:, :10], y_train, x_test[:, :10], y_test, train_groups=groups)["r2_mean"]
    assert informative_only > 0.6  # the setting is readable ...
    assert abs(with_still - informative_only) < 0.02  # ... and the still features change nothing (unfloored: -1e6)


def test_non_finite_features_are_reported_not_raised():
    x = np.ones((20, 3))
    x[4, 1] = np.inf
    result = linear_probe(x, np.arange(20.0), np.ones((10, 3)), np.arange(10.0))
    assert result["r2_mean"] is None and result["error"] == "non-finite features" and result["r2"] == [None]


def test_action_history_lags_the_actions_and_pads_the_episode_start():
    action = np.arange(1, 11, dtype=np.float32).reshape(5, 2)  # (L=5, A=2): rows [1,2], [3,4], ...
    history = action_history({"action": action}, window=3)
    assert history.shape == (5, 6)
    np.testing.assert_array_equal(history[0], [1, 2, 0, 0, 0, 0])  # nothing before the start
    np.testing.assert_array_equal(history[4], [9, 10, 7, 8, 5, 6])  # newest first: a[4], a[3], a[2]
    with pytest.raises(ValueError, match="window"):
        action_history({"action": action}, window=0)


def test_action_control_scores_a_state_made_of_recent_actions_and_not_one_made_of_the_start():
    rng = np.random.default_rng(0)

    def episodes(n: int, memory: bool) -> list[dict]:
        out = []
        for _ in range(n):
            action = rng.uniform(-1, 1, size=(200, 2)).astype(np.float32)
            # A system that forgets its start (the state is the last 4 actions' sum) or one that remembers it.
            if memory:
                state = np.repeat(rng.normal(size=(1, 2)), 200, 0) + 0.01 * np.cumsum(action, 0)
            else:
                state = sum(np.roll(action, j, 0) * (np.arange(200) >= j)[:, None] for j in range(4))
            out.append({"action": action, "state": state.astype(np.float32)})
        return out

    forgetful = action_control(episodes(6, False), episodes(3, False), window=8)
    assert forgetful["feature"] == "actions@8" and forgetful["r2_mean"] > 0.95
    assert action_control(episodes(6, False), episodes(3, False), window=1)["r2_mean"] < 0.5  # too short
    assert action_control(episodes(6, True), episodes(3, True), window=8)["r2_mean"] < 0.1


def test_alternate_episode_probe_reads_a_code_that_only_holds_on_the_videos_it_was_fitted_on():
    # Features = the state through a per-video linear map: the map of the training videos holds for every
    # training episode (alternate halves: R² near 1), the eval videos' map is another (the main probe fails).
    rng = np.random.default_rng(3)
    seen_map, new_map = rng.normal(size=(3, 12)), rng.normal(size=(3, 12))
    states = [np.cumsum(rng.normal(size=(80, 3)), 0) for _ in range(8)]
    seen = [y @ seen_map + 0.05 * rng.normal(size=(80, 12)) for y in states[:6]]
    new = [y @ new_map for y in states[6:]]
    result = alternate_episode_probe(seen, states[:6])
    assert result["r2_mean"] > 0.95 and result["n_train"] == 240 and result["n_test"] == 240
    x_fit, y_fit = np.concatenate(seen), np.concatenate(states[:6])
    across = linear_probe(x_fit, y_fit, np.concatenate(new), np.concatenate(states[6:]),
                          train_groups=np.repeat(np.arange(6), 80))
    assert across["r2_mean"] < 0.5
    with pytest.raises(ValueError, match=">= 4 episodes"):
        alternate_episode_probe(seen[:3], states[:3])


def test_r2_by_group_scores_each_video_of_the_test_set_with_the_same_probe():
    # Test rows from two "videos": on one the features hold the target as in training, on the other they are
    # noise. The per-group R² tells them apart; the pooled R² sits between.
    rng = np.random.default_rng(4)
    y_train, groups = _episodes(rng, 6, 100, 2)
    mix = rng.normal(size=(2, 8))
    y_test, _ = _episodes(rng, 2, 100, 2)
    x_test = np.vstack([y_test[:100] @ mix, rng.normal(size=(100, 8)) * 5])
    labels = np.array(["rocket"] * 100 + ["coffee"] * 100)
    result = linear_probe(y_train @ mix, y_train, x_test, y_test, train_groups=groups, test_groups=labels)
    by_video = result["r2_by_group"]
    assert list(by_video) == ["rocket", "coffee"]
    assert by_video["rocket"] > 0.95 and by_video["coffee"] < 0.2
    assert by_video["coffee"] < result["r2_mean"] < by_video["rocket"]
    with pytest.raises(ValueError, match="labels"):
        linear_probe(y_train @ mix, y_train, x_test, y_test, test_groups=labels[:10])
