"""Statistics for return curves and aggregate scores, following Agarwal et al. (2021),
"Deep Reinforcement Learning at the Edge of the Statistical Precipice" (NeurIPS).

- Curves: mean over runs (seeds) per step with a percentile-bootstrap confidence band over runs.
- Aggregates: returns normalised per task (DMC returns lie in [0, 1000]), then the interquartile mean (IQM)
  over all runs × tasks, with a *stratified* bootstrap CI: runs are resampled with replacement within each
  task, so every resample keeps the task mix.

Every function takes a `seed` and builds its own `numpy.random.Generator`, so results are reproducible.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence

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


def _mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def _median(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.median(x, axis=axis)


METRICS: dict[str, Callable[..., np.ndarray]] = {"iqm": iqm, "mean": _mean, "median": _median}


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
    fn = METRICS[metric] if isinstance(metric, str) else metric
    tasks = [np.asarray(v, dtype=float) for _, v in sorted(scores_by_task.items()) if len(v)]
    if not tasks:
        raise ValueError("no scores to aggregate")
    pooled = np.concatenate(tasks)
    point = float(fn(pooled[None, :], axis=-1)[0])
    rng = np.random.default_rng(seed)
    resampled = np.concatenate([s[rng.integers(len(s), size=(n_boot, len(s)))] for s in tasks], axis=1)
    boot = fn(resampled, axis=-1)  # (n_boot,)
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
