"""Figures of the report: return curves (5.1), ablations (5.2–5.4) and aggregate scores.

Every function takes a `load_runs` frame and returns a `matplotlib.figure.Figure` built without pyplot
(no global state, no GUI backend), so it works headless and displays in notebooks. Curves are the mean
over runs (seeds) with a 95% bootstrap band; one panel per task (and background, when there are several).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter, MaxNLocator, ScalarFormatter

from btrl.analysis.reference import reference_curves, reference_kind, reference_summary
from btrl.analysis.runs import ablation_keys, ablation_runs, eval_returns
from btrl.analysis.stats import DMC_MAX_RETURN, N_BOOT, aggregate, improvement_probabilities, mean_and_band
from btrl.errors import ConfigError

# Fixed colours for the report's methods so they match across figures; others take the next free colour.
_KNOWN_COLORS = {"btrl": "tab:blue", "barlow": "tab:blue", "cvrl": "tab:orange", "infonce": "tab:orange",
                 "dreamer": "tab:green", "reconstruction": "tab:green"}
_SPARE_COLORS = ["tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]
_REFERENCE_COLORS = ["dimgray", "saddlebrown", "darkolivegreen", "rebeccapurple", "teal"]


def objective_colors(objectives: Sequence[str]) -> dict[str, str]:
    """A stable colour per objective name (btrl blue, cvrl orange, dreamer green, others after)."""
    colors, spare = {}, iter(_SPARE_COLORS * 4)
    for name in sorted(set(map(str, objectives))):
        colors[name] = _KNOWN_COLORS.get(name.lower()) or next(spare)
    return colors


def _figure(panels: int, width: float = 4.2, height: float = 3.2) -> tuple[Figure, list]:
    ncols = min(3, panels)
    nrows = -(-panels // ncols)
    width = max(width * ncols, 6.0)  # room for the legend under a single panel
    fig = Figure(figsize=(width, height * nrows + 0.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel().tolist()
    for ax in axes[panels:]:
        ax.set_visible(False)
    return fig, axes[:panels]


def _panel_keys(df: pd.DataFrame) -> tuple[list[tuple[str, str]], bool]:
    keys = sorted(df[["task", "background"]].drop_duplicates().itertuples(index=False, name=None))
    return keys, df["background"].nunique() > 1


def _style_axis(ax, task: str, background: str, show_background: bool, ylabel: str) -> None:
    # The background always: clean and natural runs of one task must not look alike.
    ax.set_title(f"{task}\n({background} background)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.grid(alpha=0.3)


def _legend(fig: Figure, axes: list) -> None:
    handles: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    if handles:
        # About two entries fit under each panel column.
        ncols = max(1, min(len(handles), 2 * min(3, len(axes)) - (len(axes) == 1)))
        fig.legend(handles.values(), handles.keys(), loc="outside lower center", ncols=ncols, frameon=False)


def _band(ax, curve: pd.DataFrame, color: str, label: str) -> None:
    ax.plot(curve["step"], curve["mean"], color=color, label=label, lw=1.8)
    ax.fill_between(curve["step"], curve["low"], curve["high"], color=color, alpha=0.2, lw=0)


def _overlay_reference(ax, task: str, background: str, max_step: float) -> bool:
    """Dashed published curves of the matching setting up to `max_step`; False when there is none to draw."""
    curves = reference_curves(task=task, background=reference_kind(background))
    curves = curves[curves["env_step"] <= max_step * 1.02]
    kind = reference_kind(background)
    for i, (method, curve) in enumerate(curves.groupby("method", sort=True)):
        ax.plot(curve["env_step"], curve["eval_return"], ls="--", lw=1.2,
                color=_REFERENCE_COLORS[i % len(_REFERENCE_COLORS)], label=f"{method} (published, {kind})")
    return not curves.empty


# Axis labels of the tags btrl logs; any other tag is its own label.
_TAG_LABELS = {"eval/return": "eval return", "train/return": "training episode return"}


def _ylabel(tag: str) -> str:
    return _TAG_LABELS.get(tag, tag)


def _shared_steps(curve: pd.DataFrame, runs: int) -> tuple[pd.DataFrame, str]:
    """The steps every one of a series' `runs` runs reaches, and its `n` label; all steps, `n=a–b` per step, when
    they share none (runs with disjoint evaluation schedules): a point is never silently one run of "n=2"."""
    shared = curve[curve["n"] == runs]
    if len(shared):
        return shared, f"n={runs}"
    low, high = int(curve["n"].min()), int(curve["n"].max())
    return curve, (f"n={low}" if low == high else f"n={low}–{high}") + " per step"


def _series_label(objective: str, config: str) -> str:
    return f"{objective} [{config}]" if config else str(objective)


def _returns(df: pd.DataFrame, tag: str) -> pd.DataFrame:
    returns = eval_returns(df, tag=tag)
    if returns.empty:
        raise ConfigError(f"no '{tag}' metrics in these runs")
    return returns


def plot_returns(df: pd.DataFrame, tag: str = "eval/return", tasks: Sequence[str] | None = None,
                 objectives: Sequence[str] | None = None, reference: bool = False, n_boot: int = N_BOOT,
                 ci: float = 0.95, seed: int = 0, lines: Mapping[str, float] | None = None) -> Figure:
    """Return vs environment steps, one panel per task, one colour per objective (Figure 5.1).

    Lines are means over runs, bands the `ci` bootstrap interval. Runs whose configs differ beyond the seed
    (the `config` column of `load_runs`) are separate curves, `objective [what differs]`. `reference=True`
    adds the published curves (dashed) of the matching setting (clean or natural backgrounds) up to the runs'
    last step, and warns naming the panels that have none. `lines` draws horizontal lines in every panel,
    e.g. `{"goal: 3x random": 127.8}`.
    """
    returns = _returns(df, tag)
    if tasks is not None:
        returns = returns[returns["task"].isin(tasks)]
    if objectives is not None:
        returns = returns[returns["objective"].isin(objectives)]
    if returns.empty:
        raise ConfigError(f"no runs left after filtering tasks={tasks} objectives={objectives}")
    returns = returns.assign(_series=[_series_label(o, c) for o, c in zip(returns["objective"], returns["config"])])
    curves = mean_and_band(returns, by=["task", "background", "objective", "_series"], n_boot=n_boot, ci=ci,
                           seed=seed)
    colors = objective_colors(curves["objective"].unique())
    keys, show_background = _panel_keys(returns)
    fig, axes = _figure(len(keys))
    missing, dropped = [], []
    for ax, (task, background) in zip(axes, keys):
        panel = curves[(curves["task"] == task) & (curves["background"] == background)]
        series = panel[["objective", "_series"]].drop_duplicates().itertuples(index=False, name=None)
        for k, (objective, name) in enumerate(sorted(series)):
            runs = returns[(returns["task"] == task) & (returns["background"] == background)
                           & (returns["_series"] == name)]["run"].nunique()
            curve, n_label = _shared_steps(panel[panel["_series"] == name], runs)
            if len(curve) < (panel["_series"] == name).sum():
                dropped.append(f"{name} on {task} ({background}): {(panel['_series'] == name).sum() - len(curve)}")
            _band(ax, curve, colors[objective], f"{name} ({n_label})" if len(keys) == 1 else name)
            if k and panel[panel["objective"] == objective]["_series"].nunique() > 1:
                ax.get_lines()[-1].set_linestyle((0, (5, 1 + k)))  # same objective, other config: dashes
        if reference and not _overlay_reference(ax, task, background, panel["step"].max()):
            missing.append(f"{task} ({background}, up to {panel['step'].max():,} env steps)")
        for i, (name, value) in enumerate((lines or {}).items()):
            ax.axhline(value, color="black", ls=":", lw=1.2, label=name, alpha=0.8 - 0.2 * i)
        _style_axis(ax, task, background, show_background, _ylabel(tag))
    if dropped:
        warnings.warn(f"{tag} curves show only the steps all their runs reach; steps left out: "
                      + "; ".join(dropped), stacklevel=2)
    if missing:
        warnings.warn(f"no published curve for {'; '.join(missing)}; published curves: {reference_summary()}",
                      stacklevel=2)
    _legend(fig, axes)
    return fig


def _format_value(value: Any) -> str:
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return str(int(value))
    return f"{value:g}" if isinstance(value, (float, np.floating)) else str(value)


def plot_ablation(df: pd.DataFrame, key: str, tag: str = "eval/return", tasks: Sequence[str] | None = None,
                  where: Mapping[str, Any] | None = None, others: str = "mode", n_boot: int = N_BOOT,
                  ci: float = 0.95, seed: int = 0) -> Figure:
    """Return curves with one line per value of the override `key` (Figures 5.2–5.4), a panel per task.

    Only runs that set `key` (directly or through their config) are drawn, on the tasks where it takes
    several values. Other varying keys are held at their most common value (`others="mode"`, see
    `ablation_runs`) or pooled (`"pool"`); `where` keeps runs whose columns equal the given values
    (e.g. `{"objective.lambd": 0.01}`).
    """
    returns = ablation_runs(_returns(df, tag), key, others=others)
    for column, value in (where or {}).items():
        returns = returns[returns[column] == value]
    if tasks is not None:
        returns = returns[returns["task"].isin(tasks)]
    if returns.empty:
        raise ConfigError(f"no runs with a value for '{key}'")
    # Panels where the key takes a single value show no ablation (e.g. the main comparison's runs, whose
    # default value comes from their config): drop them unless nothing else is left.
    values_per_panel = returns.groupby(["task", "background"])[key].transform("nunique")
    if (values_per_panel > 1).any():
        returns = returns[values_per_panel > 1]
    several_objectives = returns["objective"].nunique() > 1
    returns = returns.assign(_series=[
        (f"{o} " if several_objectives else "") + f"{key}={_format_value(v)}"
        for o, v in zip(returns["objective"], returns[key])])
    triples = returns[["objective", key, "_series"]].drop_duplicates().itertuples(index=False, name=None)
    order = [series for _, _, series in sorted(triples, key=lambda t: (t[0], _sort_key(t[1])))]
    cmap = _ablation_colors(len(order))
    curves = mean_and_band(returns, by=["task", "background", "_series"], n_boot=n_boot, ci=ci, seed=seed)
    keys, show_background = _panel_keys(returns)
    fig, axes = _figure(len(keys))
    for ax, (task, background) in zip(axes, keys):
        panel = curves[(curves["task"] == task) & (curves["background"] == background)]
        for i, series in enumerate(order):
            curve = panel[panel["_series"] == series]
            if len(curve):
                _band(ax, curve, cmap[i], series)
        _style_axis(ax, task, background, show_background, _ylabel(tag))
    fig.suptitle(f"Effect of {key}")
    _legend(fig, axes)
    return fig


def _sort_key(value: Any) -> tuple:
    # Numbers in numeric order, then everything else as text.
    return (0, float(value), "") if isinstance(value, (int, float, np.number)) else (1, 0.0, str(value))


def _ablation_colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(x) for x in np.linspace(0.0, 0.85, n)] if n > 1 else [cmap(0.0)]


def _group_columns(returns: pd.DataFrame) -> list[str]:
    """objective, plus background and config where the runs have several."""
    by = ["objective"]
    by += ["background"] if returns["background"].nunique() > 1 else []
    by += ["config"] if (returns["config"] != "").any() else []
    return by


def _score_axis(ax, low: float, high: float) -> None:
    """A few readable ticks on a padded range: bars never sit on the edges, labels never run together."""
    span = high - low
    pad = 0.08 * span if span > 0 else max(abs(high) * 0.05, 1e-3)
    ax.set_xlim(low - pad, high + pad)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=4, min_n_ticks=2))
    # As many decimals as the tick spacing needs (a fixed "%.3g" read 0.0747 three times on a narrow interval);
    # no offset or exponent, which a reader of a score axis would miss.
    formatter = ScalarFormatter(useOffset=False)
    formatter.set_scientific(False)
    ax.xaxis.set_major_formatter(formatter)


def plot_aggregate(df: pd.DataFrame, metrics: Sequence[str] = ("iqm", "mean"), last: int = 1,
                   max_step: int | None = None, n_boot: int = N_BOOT, ci: float = 0.95, seed: int = 0) -> Figure:
    """IQM (and mean) of final eval returns normalised by 1000, per objective, with stratified-bootstrap CIs.

    Each run contributes the mean of its last `last` evaluations (at steps ≤ `max_step` if given); runs of
    different configs (the `config` column) are separate bars.
    """
    returns = _returns(df, "eval/return")
    by = _group_columns(returns)
    table = aggregate(returns, by=by, metrics=metrics, last=last, max_step=max_step, n_boot=n_boot, ci=ci,
                      seed=seed)
    table["label"] = [_series_label(o, " / ".join(str(r[c]) for c in by[1:] if r[c] != ""))
                      for o, (_, r) in zip(table["objective"], table.iterrows())]
    labels = sorted(table["label"].unique())
    colors = objective_colors(table["objective"].unique())
    fig = Figure(figsize=(3.6 * len(metrics), 0.55 * len(labels) + 1.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(metrics), sharey=True)).tolist()
    for ax, metric in zip(axes, metrics):
        rows = table[table["metric"] == metric].set_index("label")
        for y, label in enumerate(labels):
            row = rows.loc[label]
            color = colors[str(row["objective"])]
            ax.barh(y, row["high"] - row["low"], left=row["low"], height=0.6, color=color, alpha=0.6)
            ax.plot([row["estimate"]] * 2, [y - 0.3, y + 0.3], color="black", lw=1.5)
        ax.set_yticks(range(len(labels)), labels)
        ax.set_title({"iqm": "IQM"}.get(metric, metric.capitalize()))
        ax.set_xlabel(f"normalised score (return / {DMC_MAX_RETURN:g})")
        _score_axis(ax, float(rows["low"].min()), float(rows["high"].max()))
        ax.grid(axis="x", alpha=0.3)
    tasks, runs = table["tasks"].max(), table["runs"].sum() // max(len(metrics), 1)
    fig.suptitle(f"Final eval return: {tasks} task(s), {runs} run(s), {ci:.0%} stratified bootstrap CIs",
                 fontsize="medium")
    return fig


def plot_improvement(df: pd.DataFrame, last: int = 1, max_step: int | None = None, n_boot: int = N_BOOT,
                     ci: float = 0.95, seed: int = 0) -> Figure:
    """P(X > Y) of final eval returns for every pair of objectives (rliable's probability of improvement).

    One bar per ordered pair (the pairs with X first in alphabetical order), the `ci` stratified-bootstrap
    interval as the bar and the estimate as the tick; 0.5 (no difference) dotted. Raises ConfigError when
    fewer than two objectives share a task.
    """
    returns = _returns(df, "eval/return")
    table = improvement_probabilities(returns, by=_group_columns(returns), last=last, max_step=max_step,
                                      n_boot=n_boot, ci=ci, seed=seed)
    table = table[table["x"] < table["y"]]  # P(Y > X) = 1 - P(X > Y): one of each pair
    if table.empty:
        raise ConfigError("no two objectives (or configs) share a task: no probability of improvement")
    fig = Figure(figsize=(6.0, 0.55 * len(table) + 1.6), layout="constrained")
    ax = fig.subplots()
    labels = [f"P({x} > {y})" for x, y in zip(table["x"], table["y"])]
    for i, row in enumerate(table.itertuples(index=False)):
        ax.barh(i, row.high - row.low, left=row.low, height=0.6, color="tab:purple", alpha=0.5)
        ax.plot([row.estimate] * 2, [i - 0.3, i + 0.3], color="black", lw=1.5)
    ax.axvline(0.5, color="gray", ls=":", lw=1.2)
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlim(-0.03, 1.03)  # estimates of exactly 0 or 1 stay visible
    ax.set_xlabel("probability of improvement (a run of X beats a run of Y on the same task)")
    ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"Final eval return, {int(table['tasks'].max())} task(s), {ci:.0%} stratified bootstrap CIs",
                 fontsize="medium")
    return fig


def ablation_filename(key: str) -> str:
    """File name for the ablation figure of `key`, e.g. `ablation_objective_proj_dim.png`."""
    return "ablation_" + re.sub(r"[^A-Za-z0-9_-]+", "_", key).strip("_") + ".png"


def save_all(df: pd.DataFrame, out_dir: str | Path, reference: bool = False, dpi: int = 120,
             n_boot: int = N_BOOT) -> list[Path]:
    """Write every figure the data supports to `out_dir` (bands and intervals from `n_boot` bootstrap samples);
    returns the PNG paths.

    returns.png and aggregate.png (eval returns), probability_of_improvement.png (two or more objectives on a
    task), ablation_<key>.png per override key with several values, train_returns.png (training episode
    returns). Warns naming the runs that have no evaluation yet. Raises ConfigError if there is nothing to plot.
    """
    tags = set(df["tag"].unique())
    figures: list[tuple[str, Figure]] = []
    if "eval/return" in tags:
        evaluated = set(df[df["tag"] == "eval/return"]["run"])
        unevaluated = [r for r in df["run"].unique() if r not in evaluated]
        if unevaluated:
            warnings.warn(f"{len(unevaluated)} run(s) have no evaluation yet and are not in the eval figures: "
                          + ", ".join(unevaluated), stacklevel=2)
        figures.append(("returns.png", plot_returns(df, reference=reference, n_boot=n_boot)))
        figures.append(("aggregate.png", plot_aggregate(df, n_boot=n_boot)))
        try:
            figures.append(("probability_of_improvement.png", plot_improvement(df, n_boot=n_boot)))
        except ConfigError:
            pass  # one objective only: nothing to compare
        for key in ablation_keys(df):
            figures.append((ablation_filename(key), plot_ablation(df, key, n_boot=n_boot)))
    if "train/return" in tags:
        figures.append(("train_returns.png", plot_returns(df, tag="train/return", n_boot=n_boot)))
    if not figures:
        raise ConfigError("nothing to plot: no 'eval/return' or 'train/return' metrics in these runs")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figures:
        fig.savefig(out_dir / name, dpi=dpi, bbox_inches="tight")
        paths.append(out_dir / name)
    return paths
