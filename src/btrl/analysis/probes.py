"""Linear probes of a frozen world model's latent state: does it hold the task's state, and the background?

`linear_probe` is the instrument (ridge regression, penalty by cross-validation over training episodes);
`latent_features` filters episodes through a world model (posterior, and the prior k steps open-loop);
`probe_world_model` runs every probe of the representation benchmark on train / test episodes:

    state      the task's state vector (dm_control's observation) from the posterior feature
    state@k    the same from the prior feature k steps open-loop (the actor plans on these)
    state_seen the state again, but fitted on half of the training episodes and scored on the other half:
               the same videos behind other episodes. Against `state` (scored on the eval videos) it tells
               a latent that reads the agent only through footage it was trained on from one that ignores
               the footage; with >= 4 training episodes
    reward     the reward from the posterior feature
    background an 8 x 8 grey copy of the background frame alone, from the posterior feature (leakage:
               high R² means the latent spends capacity on the distractor); natural backgrounds only.
               Fitted on the first half (in time) of each training episode, scored on the second half: it
               asks whether the latent keeps the distractor, not whether a decoder generalises to new footage

Features are deter ⊕ the stochastic state's *expectation* (not a sample): the Gaussian's mean, or a
categorical model's class probabilities. The probe measures what the state holds, not the sampling noise.
Train and test sets are separate episodes; the caller draws the test episodes on the eval videos.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

# Ridge penalties searched (on standardised features and targets).
ALPHAS = tuple(np.logspace(-2, 5, 15))
# A test target whose std is below this (relative to max(1, |mean|)) cannot be scored: reported as skipped.
MIN_TEST_STD = 1e-6
# A feature's standardising scale is at least this fraction of the root-mean-square feature std. A feature that
# is (nearly) constant on the training set carries nothing to learn, but dividing by its tiny std makes any
# movement on the test set enormous: a categorical latent's class probabilities resting at the unimix floor
# turned a state R² into -51 that way. Most of such a latent's features rest there, so the median std is one of
# theirs; the RMS is set by the features that move. Features of ordinary spread are untouched.
MIN_FEATURE_SCALE = 1e-2
BACKGROUND_SIZE = 8  # side of the grey background copy the leakage probe predicts


def episode_folds(groups: np.ndarray, max_folds: int = 5) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """(train, validation) index pairs with whole episodes on each side (GroupKFold); None if < 2 episodes."""
    from sklearn.model_selection import GroupKFold

    n_groups = len(np.unique(groups))
    if n_groups < 2:
        return None
    folds = GroupKFold(n_splits=min(max_folds, n_groups))
    return list(folds.split(np.zeros(len(groups)), groups=groups))


def _as_2d(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, np.float64)
    return y[:, None] if y.ndim == 1 else y.reshape(len(y), -1)


def linear_probe(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray, test_y: np.ndarray,
                 train_groups: np.ndarray | None = None, alphas: Sequence[float] = ALPHAS,
                 test_groups: np.ndarray | None = None) -> dict:
    """Ridge probe train -> test: {'r2': per target dim (None where skipped), 'r2_mean', 'skipped', ...}.

    test_groups (one label per test row, e.g. the background video): also 'r2_by_group', the same fitted
    probe's mean R² on each group's rows alone (against that group's own mean), to see which footage hides
    the target.

    Features and targets are standardised with the training set's statistics (a feature's scale floored at
    MIN_FEATURE_SCALE x the RMS feature std, so near-constant features are not blown up); the penalty is chosen by
    cross-validation on the training set alone, folds by `train_groups` (episode ids) so that the frames of
    one episode are never on both sides (with None: efficient leave-one-out). R² is against the test
    targets' own mean, so it is negative when the probe is worse than predicting that mean. Test targets of
    (near) zero variance are listed in 'skipped' and left out of 'r2_mean'.
    """
    from sklearn.linear_model import RidgeCV
    from sklearn.preprocessing import StandardScaler

    train_x, test_x = np.asarray(train_x, np.float64), np.asarray(test_x, np.float64)
    train_y, test_y = _as_2d(train_y), _as_2d(test_y)
    if train_x.ndim != 2 or test_x.ndim != 2 or train_x.shape[1] != test_x.shape[1]:
        raise ValueError(f"features must be (N, D) with the same D, got {train_x.shape} and {test_x.shape}")
    if len(train_x) != len(train_y) or len(test_x) != len(test_y) or train_y.shape[1] != test_y.shape[1]:
        raise ValueError(f"features and targets disagree: x {train_x.shape}/{test_x.shape}, "
                         f"y {train_y.shape}/{test_y.shape}")
    if not (np.isfinite(train_x).all() and np.isfinite(test_x).all()):
        # A diverged world model (e.g. overflowing state means): nothing to score, but the benchmark goes on.
        dims = train_y.shape[1]
        return {"r2": [None] * dims, "r2_mean": None, "skipped": list(range(dims)), "alpha": float("nan"),
                "n_train": len(train_x), "n_test": len(test_x), "target_std": [float(v) for v in test_y.std(0)],
                "error": "non-finite features"}
    scaler = StandardScaler().fit(train_x)
    scaler.scale_ = np.maximum(scaler.scale_, MIN_FEATURE_SCALE * np.sqrt(np.mean(scaler.scale_ ** 2)))
    y_mean, y_std = train_y.mean(0), train_y.std(0)
    y_std = np.where(y_std > 0, y_std, 1.0)
    folds = episode_folds(np.asarray(train_groups)) if train_groups is not None else None
    model = RidgeCV(alphas=tuple(alphas), cv=folds).fit(scaler.transform(train_x), (train_y - y_mean) / y_std)
    pred = model.predict(scaler.transform(test_x)).reshape(test_y.shape) * y_std + y_mean
    r2, skipped = _r2_per_dim(test_y, pred)
    scored = [v for v in r2 if v is not None]
    result = {"r2": r2, "r2_mean": float(np.mean(scored)) if scored else None, "skipped": skipped,
              "alpha": float(model.alpha_), "n_train": len(train_x), "n_test": len(test_x),
              "target_std": [float(s) for s in test_y.std(0)]}
    if test_groups is not None:
        test_groups = np.asarray(test_groups)
        if len(test_groups) != len(test_y):
            raise ValueError(f"test_groups has {len(test_groups)} labels for {len(test_y)} test rows")
        result["r2_by_group"] = {}
        for group in dict.fromkeys(test_groups.tolist()):
            rows = test_groups == group
            group_r2 = [v for v in _r2_per_dim(test_y[rows], pred[rows])[0] if v is not None]
            if group_r2:
                result["r2_by_group"][str(group)] = float(np.mean(group_r2))
    return result


def _r2_per_dim(y: np.ndarray, pred: np.ndarray) -> tuple[list[float | None], list[int]]:
    """R² of `pred` per dim of `y` (N, D) against y's own mean; None (and listed as skipped) where y is constant."""
    mean, std = y.mean(0), y.std(0)
    skipped = [int(i) for i in np.flatnonzero(std < MIN_TEST_STD * np.maximum(1.0, np.abs(mean)))]
    ss_res, ss_tot = ((y - pred) ** 2).sum(0), ((y - mean) ** 2).sum(0)
    return [None if i in skipped else float(1 - ss_res[i] / ss_tot[i]) for i in range(y.shape[1])], skipped


# ------------------------------------------------------------------------------------------ the latent side
@torch.no_grad()
def latent_features(world_model: torch.nn.Module, episodes: Sequence[dict[str, np.ndarray]],
                    horizons: Sequence[int] = (1, 15)) -> dict[str, list[np.ndarray]]:
    """Per episode: 'posterior' (L, F) and 'prior@k' (L - k, F) for t = k..L-1, float32 numpy.

    prior@k at time t: from the posterior at t - k, the prior rolled k steps open-loop with the actions
    actually taken (action[t] is the one that led to obs[t]). Filter and rollout feed each step the state's mode
    and the features are its expectation, so they are deterministic: deter ⊕ the Gaussian's mean
    (model=dreamer_v1), or deter ⊕ the class probabilities with each latent's likeliest class fed on
    (model=dreamer_v3).
    """
    rssm = world_model.rssm
    device = next(world_model.parameters()).device
    out: dict[str, list[np.ndarray]] = {"posterior": [], **{f"prior@{k}": [] for k in horizons}}
    for ep in episodes:
        obs = torch.as_tensor(ep["obs"], device=device)[None]  # (1, L, H, W, 3) uint8
        action = torch.as_tensor(ep["action"], device=device)[None]  # (1, L, A)
        is_first = torch.as_tensor(ep["is_first"], device=device)[None]  # (1, L)
        embed = torch.cat([world_model.encode(chunk) for chunk in obs.split(128, dim=1)], 1)  # (1, L, E)
        post, _ = rssm.observe(embed, action, is_first, sample=False)
        post = post[0]  # (L, ...)
        out["posterior"].append(post.expectation().feat.float().cpu().numpy())
        length = obs.shape[1]
        for k in horizons:
            if k >= length:
                out[f"prior@{k}"].append(np.zeros((0, rssm.feat_dim), np.float32))
                continue
            state = post[:length - k]  # starts t = 0..L-k-1, one rollout each, all at once
            for j in range(1, k + 1):
                # Each step's input is the mode, as the filter's (one-hot classes for a categorical model: what
                # its network saw in training); the features are the expectation, as the posterior's.
                state = rssm.img_step(state, action[0, j:length - k + j]).mode()
            out[f"prior@{k}"].append(state.expectation().feat.float().cpu().numpy())
    return out


def action_history(episode: dict[str, np.ndarray], window: int) -> np.ndarray:
    """(L, window·A) float32: at step t the actions that led to steps t-window+1..t, newest first, zeros
    before the episode's start (action[t] is the one that led to obs[t])."""
    if window < 1:
        raise ValueError(f"action history window must be >= 1, got {window}")
    action = np.asarray(episode["action"], np.float32)  # (L, A)
    length, dims = action.shape
    padded = np.concatenate([np.zeros((window - 1, dims), np.float32), action])  # (window - 1 + L, A)
    lags = [padded[window - 1 - j: window - 1 - j + length] for j in range(window)]  # lag j: action[t - j]
    return np.concatenate(lags, 1)


def action_control(train_episodes: Sequence[dict], test_episodes: Sequence[dict], window: int,
                   target: str = "state") -> dict:
    """A probe's control without any model: ridge from the last `window` actions to `target` (state, reward).

    Where this scores as high as a world model's latent, the target is predictable from the action history
    alone (the system forgets its start), so that probe cannot tell what the model learned from pixels.
    """
    x_train, groups = _stack([action_history(ep, window) for ep in train_episodes])
    x_test, _ = _stack([action_history(ep, window) for ep in test_episodes])
    y_train = np.concatenate([ep[target] for ep in train_episodes])
    y_test = np.concatenate([ep[target] for ep in test_episodes])
    return {"feature": f"actions@{window}", **linear_probe(x_train, y_train, x_test, y_test, train_groups=groups)}


def background_targets(episode: dict[str, np.ndarray], source, split: str, size: int = 64,
                       cache_mb: float = 512, side: int = BACKGROUND_SIZE) -> np.ndarray:
    """(L, side²) grey background frame shown at each step (looked up from `video`/`frame`), in [0, 1]."""
    import cv2

    from btrl.envs.backgrounds import load_frames

    out = np.empty((len(episode["frame"]), side * side), np.float32)
    cache: dict[str, np.ndarray] = {}
    for t, (video, frame) in enumerate(zip(episode["video"], episode["frame"])):
        if video not in cache:
            frames = load_frames(source, str(video), split, size, False, cache_mb)  # what the env composited
            cache[video] = np.stack([cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (side, side),
                                                interpolation=cv2.INTER_AREA) for f in frames])
        out[t] = cache[video][frame].reshape(-1) / 255.0
    return out


def alternate_episode_probe(features: Sequence[np.ndarray], targets: Sequence[np.ndarray],
                            test_groups: np.ndarray | None = None) -> dict:
    """linear_probe fitted on episodes 0, 2, 4, ... and scored on 1, 3, 5, ... of one set (>= 4 episodes).

    Both halves come from the same videos, so this asks whether the latent holds the target behind footage
    it was trained on; the main probe's test on the eval videos asks whether that survives new footage.
    test_groups: labels of the scored rows (episodes 1, 3, 5, ... stacked), for 'r2_by_group'.
    """
    if len(features) != len(targets) or len(features) < 4:
        raise ValueError(f"need >= 4 episodes with one target each, got {len(features)} and {len(targets)}")
    x_fit, groups = _stack(features[0::2])
    x_test, _ = _stack(features[1::2])
    return linear_probe(x_fit, np.concatenate(targets[0::2]), x_test, np.concatenate(targets[1::2]),
                        train_groups=groups, test_groups=test_groups)


def _videos(episodes: Sequence[dict], lengths: Sequence[int]) -> np.ndarray | None:
    """The background video of each feature row (the last `length` steps of each episode); None if clean."""
    if not all("video" in ep for ep in episodes):
        return None
    return np.concatenate([np.asarray(ep["video"]).astype(str)[len(ep["video"]) - n:]
                           for ep, n in zip(episodes, lengths)])


# ------------------------------------------------------------------------------------------ the benchmark
def _stack(parts: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate per-episode arrays; also return the episode id of every row (the CV groups)."""
    groups = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    return np.concatenate(parts), groups


def probe_world_model(world_model: torch.nn.Module, train_episodes: Sequence[dict], test_episodes: Sequence[dict],
                      horizons: Sequence[int] = (1, 15), backgrounds: tuple | None = None) -> dict[str, dict]:
    """Every probe: {'state', 'state@k', 'reward'[, 'state_seen'][, 'background']} -> linear_probe's dict
    (+ 'feature'); 'state_seen' with >= 4 training episodes.

    backgrounds: (source, train split, test split, env size, cache_mb) to score leakage (on the training
    episodes: first halves fit, second halves score); None on clean runs.
    Episodes need `state` (and `video`/`frame` for the leakage probe).
    """
    for ep in (*train_episodes, *test_episodes):
        if "state" not in ep:
            raise ValueError("probing needs episodes with a `state` array (collected by this version of btrl)")
    was_training = world_model.training
    world_model.eval()
    try:
        feats = {"train": latent_features(world_model, train_episodes, horizons),
                 "test": latent_features(world_model, test_episodes, horizons)}
    finally:
        world_model.train(was_training)
    episodes = {"train": train_episodes, "test": test_episodes}

    def fit(feature: str, targets: dict[str, list[np.ndarray]], by_video: bool = False) -> dict:
        x_train, groups = _stack(feats["train"][feature])
        x_test, _ = _stack(feats["test"][feature])
        videos = _videos(test_episodes, [len(f) for f in feats["test"][feature]]) if by_video else None
        result = linear_probe(x_train, np.concatenate(targets["train"]), x_test, np.concatenate(targets["test"]),
                              train_groups=groups, test_groups=videos)
        return {"feature": feature, **result}

    results = {"state": fit("posterior", {s: [ep["state"] for ep in episodes[s]] for s in episodes}, True),
               "reward": fit("posterior", {s: [ep["reward"] for ep in episodes[s]] for s in episodes})}
    for k in horizons:
        # prior@k rows are t = k..L-1: the targets of those steps.
        results[f"state@{k}"] = fit(f"prior@{k}", {s: [ep["state"][k:] for ep in episodes[s]] for s in episodes})
    if len(train_episodes) >= 4:  # two per half at least: the penalty is cross-validated over episodes
        posterior = feats["train"]["posterior"]
        results["state_seen"] = {"feature": "posterior", **alternate_episode_probe(
            posterior, [ep["state"] for ep in train_episodes],
            _videos(train_episodes[1::2], [len(f) for f in posterior[1::2]]))}
    if backgrounds is not None:
        # Leakage asks whether the latent keeps the distractor, not whether a pixel decoder generalises to footage
        # it has never seen (a handful of eval videos would make that a different, noisier question). So it is
        # fitted on the first half (in time) of every training episode and scored on the second half: the same
        # videos, other frames.
        source, train_split, _, size, cache_mb = backgrounds
        grey = [background_targets(ep, source, train_split, size, cache_mb) for ep in train_episodes]
        halves = [len(g) // 2 for g in grey]
        posterior = feats["train"]["posterior"]
        x_fit, groups = _stack([f[:h] for f, h in zip(posterior, halves)])
        x_test, _ = _stack([f[h:] for f, h in zip(posterior, halves)])
        results["background"] = {"feature": "posterior", **linear_probe(
            x_fit, np.concatenate([g[:h] for g, h in zip(grey, halves)]), x_test,
            np.concatenate([g[h:] for g, h in zip(grey, halves)]), train_groups=groups)}
    return results
