"""Statistics for return curves and aggregate scores, following Agarwal et al. (2021),
"Deep Reinforcement Learning at the Edge of the Statistical Precipice" (NeurIPS).

- Curves: mean over runs (seeds) per step with a percentile-bootstrap confidence band over runs.
- Aggregates: returns normalised per task (DMC returns lie in [0, 1000]), then the interquartile mean (IQM)
  over all runs × tasks, with a *stratified* bootstrap CI: runs are resampled with replacement within each
  task, so every resample keeps the task mix.
- Probability of improvement P(X > Y): per task the probability that a run of X scores higher than a run of
  Y (Mann-Whitney U / (n_x n_y)), averaged over tasks, with a stratified bootstrap CI.

The metrics and the interval estimates are rliable's (Agarwal et al.'s library, the `analysis` extra:
`pip install 'btrl[analysis]'`, which pins pandas < 3 so that rliable's `arch` imports):
`rliable.metrics.aggregate_iqm`, `aggregate_mean`, `aggregate_median`, `probability_of_improvement`, and
`rliable.library.get_interval_estimates` (percentile stratified bootstrap) wherever every task has the same
number of runs, which is the score matrix rliable takes. btrl's own resampler, the same stratified bootstrap,
is kept only for tasks with different numbers of runs (a crashed seed), which rliable's matrices cannot hold.

Every function takes a `seed` and builds its own `numpy.random.Generator`, so results are reproducible.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd

from btrl.analysis.runs import eval_returns

DMC_MAX_RETURN = 1000.0
N_BOOT = 2000


# ------------------------------------------------------------------------------------------- point stats
def iqm(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: mean of the middle 50% after dropping int(n/4) values from each end.

    Same cut as `scipy.stats.trim_mean(x, 0.25)`; `axis=None` pools every value.
    """
    x = np.asarray(x, dtype=float)
    if axis is None:
        x, axis = x.reshape(-1), 0
    x = np.sort(np.moveaxis(x, axis, -1), axis=-1)
    n = x.shape[-1]
    if n == 0:
        raise ValueError("iqm of an empty array")
    cut = int(0.25 * n)
    return x[..., cut:n - cut].mean(axis=-1)


def _rliable_metrics():
    try:
        from rliable import metrics
    except ImportError as error:
        raise ImportError("btrl.analysis's aggregate scores use rliable: pip install 'btrl[analysis]'") from error
    return metrics


def _rows_of(aggregate_fn: Callable[[np.ndarray], float]) -> Callable[..., np.ndarray]:
    """An rliable aggregate of one (runs × tasks) score matrix, applied to each row of (n_boot, N) resamples."""
    def per_row(x: np.ndarray, axis: int = -1) -> np.ndarray:
        x = np.moveaxis(np.asarray(x, dtype=float), axis, -1)
        flat = x.reshape(-1, x.shape[-1])
        # IQM, mean and median pool every run × task: one row is one (1 × N) score matrix.
        return np.array([aggregate_fn(row[None, :]) for row in flat]).reshape(x.shape[:-1])
    return per_row


def _metric(name: str) -> Callable[..., np.ndarray]:
    metrics = _rliable_metrics()
    return _rows_of({"iqm": metrics.aggregate_iqm, "mean": metrics.aggregate_mean,
                     "median": metrics.aggregate_median}[name])


METRICS = ("iqm", "mean", "median")


# ------------------------------------------------------------------------------------------ bootstraps
def bootstrap_mean_band(values: np.ndarray, n_boot: int = N_BOOT, ci: float = 0.95,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs and its percentile-bootstrap band, per column of `values` (R runs, S steps).

    NaN marks a step a run did not reach; each step uses the runs that have it. Returns (mean, low, high, n),
    each of shape (S,); the band is the mean itself where only one run has the step.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        values = values[:, None]
    runs = values.shape[0]
    have = ~np.isnan(values)
    filled = np.where(have, values, 0.0)
    n = have.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = filled.sum(axis=0) / n
        # Resampling R runs with replacement = multinomial counts per run; one matrix product per band.
        counts = np.random.default_rng(seed).multinomial(runs, np.full(runs, 1.0 / runs), size=n_boot)
        boot = (counts @ filled) / (counts @ have)  # (n_boot, S); NaN where a resample missed the step
    alpha = (1.0 - ci) / 2.0
    low, high = mean.copy(), mean.copy()
    several = n > 1
    if several.any():
        with warnings.catch_warnings():  # a resample may miss every run that reached a late step
            warnings.simplefilter("ignore", RuntimeWarning)
            qs = np.nanquantile(boot[:, several], [alpha, 1.0 - alpha], axis=0)
        low[several], high[several] = qs[0], qs[1]
    return mean, low, high, n


def stratified_bootstrap_ci(scores_by_task: Mapping[str, Sequence[float]], metric: str | Callable = "iqm",
                            n_boot: int = N_BOOT, ci: float = 0.95,
                            seed: int = 0) -> tuple[float, float, float]:
    """Point estimate and percentile CI of `metric` over all runs × tasks, resampling runs within each task.

    `scores_by_task` maps task → the (normalised) scores of its runs; tasks may have different run counts.
    """
    if isinstance(metric, str) and metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; valid: {', '.join(METRICS)} or a function")
    fn = _metric(metric) if isinstance(metric, str) else metric
    tasks = [np.asarray(v, dtype=float) for _, v in sorted(scores_by_task.items()) if len(v)]
    if not tasks:
        raise ValueError("no scores to aggregate")
    if len({len(t) for t in tasks}) == 1 and isinstance(metric, str):  # a (runs x tasks) matrix: rliable's
        return _rliable_interval(tuple(map(tuple, np.stack(tasks, axis=1))), metric, n_boot, ci, seed)
    pooled = np.concatenate(tasks)
    point = float(fn(pooled[None, :], axis=-1)[0])
    rng = np.random.default_rng(seed)
    resampled = np.concatenate([s[rng.integers(len(s), size=(n_boot, len(s)))] for s in tasks], axis=1)
    boot = fn(resampled, axis=-1)  # (n_boot,)
    alpha = (1.0 - ci) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    return point, float(low), float(high)


def _rliable_library():
    try:
        from rliable import library
    except ImportError as error:  # rliable without a working arch (pandas >= 3): the analysis extra pins it
        raise ImportError("btrl.analysis's intervals use rliable.library: pip install 'btrl[analysis]' "
                          "(rliable with pandas < 3)") from error
    return library


@contextlib.contextmanager
def _seeded_global_numpy(seed: int) -> Iterator[None]:
    """rliable 1.2's StratifiedBootstrap draws its indices from numpy's global generator (`np.random.choice`),
    not from the `random_state` it is given: seed the global one for the call and put its state back after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch's note that rliable passes the deprecated `random_state`
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)


# The statistic each bootstrap sample is scored by: numpy's, equal to rliable's aggregate_iqm / _mean / _median of
# a score matrix (tested) and ~7x faster inside rliable's per-sample loop (scipy's trim_mean costs ~0.7 ms a call).
_POOLED = {"iqm": lambda m: iqm(m), "mean": np.mean, "median": np.median}


@functools.lru_cache(maxsize=4096)  # a report asks for the same group's interval for its table and its figure
def _rliable_interval(scores: tuple[tuple[float, ...], ...], metric: str, n_boot: int, ci: float,
                      seed: int) -> tuple[float, float, float]:
    """rliable's point estimate and percentile stratified-bootstrap interval of `metric` over a (runs, tasks)
    score matrix (given as nested tuples, so that it can be cached)."""
    stat = _POOLED[metric]
    with _seeded_global_numpy(seed):
        points, intervals = _rliable_library().get_interval_estimates(
            {"x": np.asarray(scores, float)}, lambda m: np.array([stat(m)]), reps=n_boot,
            confidence_interval_size=ci, random_state=np.random.RandomState(seed))
    return float(points["x"][0]), float(intervals["x"][0, 0]), float(intervals["x"][1, 0])


def _pairwise_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's probability_of_improvement of (runs_x, tasks) and (runs_y, tasks) matrices, in numpy: per task
    the Mann-Whitney U / (n_x n_y) with ties counted half, averaged over tasks. Equal to rliable's (tested) and
    ~100x faster inside its per-sample loop, where scipy's mannwhitneyu costs a millisecond a task."""
    wins = x[:, None, :] > y[None, :, :]  # (runs_x, runs_y, tasks)
    ties = x[:, None, :] == y[None, :, :]
    return float((wins + 0.5 * ties).mean(axis=(0, 1)).mean())


@functools.lru_cache(maxsize=4096)  # a notebook asks for the same pair's interval for its table and its figure
def _rliable_improvement(xs: tuple[tuple[float, ...], ...], ys: tuple[tuple[float, ...], ...], n_boot: int,
                         ci: float, seed: int) -> tuple[float, float, float]:
    """rliable's point estimate and stratified-bootstrap interval of P(X > Y) over (runs, tasks) matrices."""
    with _seeded_global_numpy(seed):
        points, intervals = _rliable_library().get_interval_estimates(
            {"xy": [np.asarray(xs, float), np.asarray(ys, float)]},
            lambda a, b: np.array([_pairwise_improvement(a, b)]), reps=n_boot, confidence_interval_size=ci,
            random_state=np.random.RandomState(seed))
    return float(points["xy"][0]), float(intervals["xy"][0, 0]), float(intervals["xy"][1, 0])


def probability_of_improvement(x_by_task: Mapping[str, Sequence[float]], y_by_task: Mapping[str, Sequence[float]],
                               n_boot: int = N_BOOT, ci: float = 0.95,
                               seed: int = 0) -> tuple[float, float, float]:
    """P(X > Y) averaged over the tasks both have (rliable's), with a stratified-bootstrap percentile CI.

    Each task's runs of X and of Y are resampled with replacement, separately, in every bootstrap sample.
    """
    tasks = sorted(set(x_by_task) & set(y_by_task))
    pairs = [(np.asarray(x_by_task[t], float), np.asarray(y_by_task[t], float)) for t in tasks
             if len(x_by_task[t]) and len(y_by_task[t])]
    if not pairs:
        raise ValueError("no task has scores of both")

    if len({len(x) for x, _ in pairs}) == 1 and len({len(y) for _, y in pairs}) == 1:
        # (runs x tasks) matrices of X and of Y: rliable's estimate, runs resampled independently per task.
        xs, ys = np.stack([x for x, _ in pairs], axis=1), np.stack([y for _, y in pairs], axis=1)
        return _rliable_improvement(tuple(map(tuple, xs)), tuple(map(tuple, ys)), n_boot, ci, seed)
    # Tasks with different run counts: rliable's per-task statistic, btrl's resampler.
    point = float(np.mean([_pairwise_improvement(x[:, None], y[:, None]) for x, y in pairs]))
    rng = np.random.default_rng(seed)
    boot = np.zeros(n_boot)
    for x, y in pairs:  # the same statistic, vectorised over resamples: U / (n_x n_y), ties count half
        bx = x[rng.integers(len(x), size=(n_boot, len(x)))][:, :, None]
        by = y[rng.integers(len(y), size=(n_boot, len(y)))][:, None, :]
        boot += ((bx > by) + 0.5 * (bx == by)).mean(axis=(1, 2)) / len(pairs)
    alpha = (1.0 - ci) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    return point, float(low), float(high)


# ------------------------------------------------------------------------------------------ data frames
def _grid_per_run(runs: pd.DataFrame, value: str) -> tuple[np.ndarray, np.ndarray]:
    """Runs' curves on the union of their steps: (R, S) matrix, linearly interpolated inside each run's range."""
    grid = np.sort(runs["step"].unique())
    rows = []
    for _, run in runs.groupby("run", sort=True):
        run = run.sort_values("step")
        x, y = run["step"].to_numpy(float), run[value].to_numpy(float)
        row = np.interp(grid, x, y)
        row[(grid < x[0]) | (grid > x[-1])] = np.nan  # never extrapolate past where a run stopped
        rows.append(row)
    return grid, np.vstack(rows)


def mean_and_band(df: pd.DataFrame, by: Sequence[str] = ("objective", "task", "background"),
                  value: str = "return", n_boot: int = N_BOOT, ci: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """Per group of `by` and step: mean over runs, bootstrap band (low, high) and number of runs `n`.

    `df` is a `load_runs` frame (eval returns are taken from it) or an `eval_returns` frame. Runs logged at
    different steps are put on the union of their steps by linear interpolation within each run's own range.
    """
    if value == "return":
        df = eval_returns(df)
    by = list(by)
    out = []
    for key, group in df.dropna(subset=[value]).groupby(by, sort=True, dropna=False):
        grid, matrix = _grid_per_run(group, value)
        mean, low, high, n = bootstrap_mean_band(matrix, n_boot=n_boot, ci=ci, seed=seed)
        frame = pd.DataFrame({"step": grid.astype(np.int64), "mean": mean, "low": low, "high": high, "n": n})
        for col, v in zip(by, key if isinstance(key, tuple) else (key,)):
            frame[col] = v
        out.append(frame)
    columns = by + ["step", "mean", "low", "high", "n"]
    return pd.concat(out, ignore_index=True)[columns] if out else pd.DataFrame(columns=columns)


def final_returns(df: pd.DataFrame, last: int = 1, max_step: int | None = None) -> pd.DataFrame:
    """One row per run: mean of its last `last` eval returns (at steps ≤ `max_step` if given)."""
    df = eval_returns(df).dropna(subset=["return"])
    if max_step is not None:
        df = df[df["step"] <= max_step]
    df = df.sort_values(["run", "step"])
    tail = df.groupby("run", sort=False).tail(last)
    meta = [c for c in df.columns if c not in ("step", "return")]
    agg = tail.groupby("run", sort=False).agg(step=("step", "max"), **{"return": ("return", "mean")})
    return df.drop_duplicates("run")[meta].merge(agg, on="run").reset_index(drop=True)


def normalize_scores(df: pd.DataFrame, low: float | Mapping[str, float] = 0.0,
                     high: float | Mapping[str, float] = DMC_MAX_RETURN, column: str = "return") -> pd.DataFrame:
    """Add `score` = (return − low) / (high − low), with bounds per task (mappings) or shared (numbers)."""
    def bound(b, task):
        return b[task] if isinstance(b, Mapping) else b

    lo = df["task"].map(lambda t: bound(low, t)).astype(float)
    hi = df["task"].map(lambda t: bound(high, t)).astype(float)
    return df.assign(score=(df[column] - lo) / (hi - lo))


def aggregate(df: pd.DataFrame, by: Sequence[str] = ("objective",), metrics: Sequence[str] = ("iqm", "mean"),
              last: int = 1, max_step: int | None = None, n_boot: int = N_BOOT, ci: float = 0.95,
              seed: int = 0, low: float | Mapping[str, float] = 0.0,
              high: float | Mapping[str, float] = DMC_MAX_RETURN) -> pd.DataFrame:
    """Aggregate normalised final returns across tasks × runs per group: estimate and stratified-bootstrap CI.

    Rows: the `by` columns, `metric`, `estimate`, `low`, `high`, `runs`, `tasks`.
    """
    scores = normalize_scores(final_returns(df, last=last, max_step=max_step), low=low, high=high)
    by = list(by)
    rows = []
    for key, group in scores.groupby(by, sort=True, dropna=False):
        per_task = {task: g["score"].to_numpy() for task, g in group.groupby("task")}
        for metric in metrics:
            point, lo, hi = stratified_bootstrap_ci(per_task, metric, n_boot=n_boot, ci=ci, seed=seed)
            key_values = key if isinstance(key, tuple) else (key,)
            rows.append({**dict(zip(by, key_values)), "metric": metric, "estimate": point, "low": lo,
                         "high": hi, "runs": len(group), "tasks": len(per_task)})
    return pd.DataFrame(rows, columns=by + ["metric", "estimate", "low", "high", "runs", "tasks"])


def improvement_probabilities(df: pd.DataFrame, by: Sequence[str] = ("objective",), last: int = 1,
                              max_step: int | None = None, n_boot: int = N_BOOT, ci: float = 0.95,
                              seed: int = 0) -> pd.DataFrame:
    """P(X > Y) on final eval returns for every ordered pair of groups (e.g. objectives), with CIs.

    Rows: `x`, `y` (the groups' labels, `by` values joined by ' / '), `estimate`, `low`, `high`, `tasks`
    (the tasks both groups have). Returns need no normalisation: the probability compares runs within a task.
    """
    finals = final_returns(df, last=last, max_step=max_step)
    by = list(by)
    finals = finals.assign(_group=finals[by].astype(str).agg(" / ".join, axis=1))
    scores = {group: {task: g["return"].to_numpy() for task, g in frame.groupby("task")}
              for group, frame in finals.groupby("_group", sort=True)}
    rows = []
    for x in scores:
        for y in scores:
            shared = set(scores[x]) & set(scores[y])
            if x == y or not shared:
                continue
            point, lo, hi = probability_of_improvement(scores[x], scores[y], n_boot=n_boot, ci=ci, seed=seed)
            rows.append({"x": x, "y": y, "estimate": point, "low": lo, "high": hi, "tasks": len(shared)})
    return pd.DataFrame(rows, columns=["x", "y", "estimate", "low", "high", "tasks"])
