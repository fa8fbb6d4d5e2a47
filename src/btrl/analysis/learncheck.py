"""The learn check's statistics and figures, computed from its results rows (results/learn_check.json).

A learn-check run is one training run on cartpole_swingup scored by its evaluations; a *row* is one setting
(experiment + overrides) run over seeds, objectives, behaviours and backgrounds. These functions are what
`benchmarks/learn_check.py` prints and plots after training and what `btrl-report` writes into the docs, so a
table in a page and the script's summary cannot disagree.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

TASK, GOAL, LAST_EVALS = "cartpole_swingup", 3.0, 2
# The return of a constant, saturated action on cartpole_swingup: where a stuck actor's evaluations land.
PLATEAU = (70.0, 77.0)
GROUP_KEYS = ("objective", "behavior", "background", "policy")


def final(evals: Sequence[float], last: int = LAST_EVALS) -> float:
    """A run's final return: the mean of its last `last` evaluations."""
    if not len(evals):
        raise ValueError("a run without evaluations has no final return")
    return float(np.mean(np.asarray(evals, float)[-last:]))


def on_plateau(evals: Sequence[float]) -> np.ndarray:
    """Which evaluations lie on the 70-77 plateau of a constant saturated action."""
    values = np.asarray(evals, float)
    return (values >= PLATEAU[0]) & (values <= PLATEAU[1])


def random_entry(random_table: Mapping[str, dict], task: str, background: str) -> dict:
    """The cached random-policy baseline of `task` on `background` (`none` or a source such as `builtin`)."""
    for key, entry in random_table.items():
        if key.startswith(f"{task}|{background}|"):
            return entry
    raise KeyError(f"no random baseline for {task} on background={background} "
                   f"(have: {', '.join(random_table)}); run benchmarks/learn_check.py --random-only")


def groups_of(runs: Iterable[dict]) -> dict[tuple, list[dict]]:
    """Runs by (objective, behaviour, background, evaluation policy), in first-seen order, each sorted by seed."""
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        groups.setdefault(tuple(run[k] for k in GROUP_KEYS), []).append(run)
    return {k: sorted(v, key=lambda r: r["seed"]) for k, v in groups.items()}


def summarize(runs: Sequence[dict], random_mean: float, n_boot: int = 2000) -> dict[str, Any]:
    """Finals per seed, their mean and IQM with 95% stratified-bootstrap intervals over seeds, seeds at the goal
    (>= 3x random) and the share of evaluations on the plateau (per evaluation, over every seed)."""
    from btrl.analysis.stats import stratified_bootstrap_ci

    finals = np.array([final(r["evals"]) for r in runs])
    stats = {}
    for metric in ("mean", "iqm"):
        point, low, high = stratified_bootstrap_ci({TASK: finals}, metric, n_boot=n_boot)
        stats[metric] = {"return": point, "ci95": [low, high], "ratio_to_random": point / random_mean}
    plateau = np.concatenate([on_plateau(r["evals"]) for r in runs])
    return {"seeds": [r["seed"] for r in runs], "finals": finals.tolist(), **stats,
            "seeds_passed": int((finals >= GOAL * random_mean).sum()),
            "plateau_share": float(plateau.mean()),
            "seeds_ending_on_plateau": int(sum(on_plateau(r["evals"])[-LAST_EVALS:].all() for r in runs))}


def curve_matrix(runs: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values): the union of the runs' evaluation steps and a (runs, steps) matrix, NaN where a run has
    no evaluation at that step (a run cut short, or an evaluation lost)."""
    steps = np.array(sorted({s for r in runs for s in r["eval_steps"]}))
    index = {s: i for i, s in enumerate(steps)}
    values = np.full((len(runs), len(steps)), np.nan)
    for i, run in enumerate(runs):
        for step, value in zip(run["eval_steps"], run["evals"]):
            values[i, index[step]] = value
    return steps, values


def _title(text: str, width_in: float) -> str:
    """A figure title from a Markdown label: without backticks, wrapped to the figure's width."""
    import textwrap

    return "\n".join(textwrap.wrap(text.replace("`", ""), width=max(40, int(width_in * 15))))


def _background_name(background: str) -> str:
    return "clean" if background == "none" else f"natural ({background})"


def plot_curves(runs: Sequence[dict], random_mean: float, path: Path, title: str = "") -> None:
    """Mean evaluation return over seeds with its bootstrap band, one panel per background; the random policy
    dotted, the goal dashed, the plateau grey."""
    from matplotlib.figure import Figure

    from btrl.analysis.stats import bootstrap_mean_band

    groups = groups_of(runs)
    backgrounds = list(dict.fromkeys(k[2] for k in groups))
    # One colour per objective x behaviour x policy, the same in every background's panel.
    colours = {key: f"C{n}" for n, key in enumerate(dict.fromkeys((k[0], k[1], k[3]) for k in groups))}
    width = 5.2 * len(backgrounds)
    fig = Figure(figsize=(width, 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(backgrounds), sharey=True))
    for ax, background in zip(axes, backgrounds):
        for (objective, behavior, bg, policy), group in groups.items():
            if bg != background:
                continue
            steps, values = curve_matrix(group)
            mean, low, high, count = bootstrap_mean_band(values)
            label = f"{objective} + {behavior}, {policy} policy (n={len(group)})"
            line, = ax.plot(steps / 1000, mean, marker="o", ms=3, label=label,
                            color=colours[(objective, behavior, policy)])
            ax.fill_between(steps / 1000, low, high, alpha=0.2, color=line.get_color(), lw=0)
        ax.axhline(random_mean, color="black", ls=":", lw=1.2, label="random policy")
        ax.axhline(GOAL * random_mean, color="black", ls="--", lw=1, label=f"goal: {GOAL:g}x random")
        ax.axhspan(*PLATEAU, color="grey", alpha=0.15, lw=0, label="plateau (constant action)")
        ax.set_title(f"{TASK}, {_background_name(background)}", fontsize=9)
        ax.set_xlabel("env steps (thousands)")
    axes[0].set_ylabel("evaluation return\n(mean over seeds, 95% CI)")
    handles = {}
    for ax in axes:
        for handle, name in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(name, handle)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncols=2, frameon=False,
               fontsize=7)
    if title:
        fig.suptitle(_title(title, width), fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def plot_finals(runs: Sequence[dict], random_mean: float, path: Path, title: str = "") -> None:
    """Per group: each seed's final (dots), the IQM with its 95% interval, the random policy and the goal."""
    from matplotlib.figure import Figure

    groups = groups_of(runs)
    width = max(4.5, 1.6 * len(groups) + 1.8)
    fig = Figure(figsize=(width, 3.8), layout="constrained")
    ax = fig.subplots()
    for i, group in enumerate(groups.values()):
        s = summarize(group, random_mean)
        low, high = s["iqm"]["ci95"]
        point = s["iqm"]["return"]
        ax.errorbar(i, point, yerr=[[point - low], [high - point]], fmt="s", color="C0", capsize=4,
                    label="IQM, 95% CI" if i == 0 else None)
        jitter = np.linspace(-0.12, 0.12, len(group)) if len(group) > 1 else [0.0]
        ax.scatter(i + np.asarray(jitter), s["finals"], color="C1", s=18, zorder=3,
                   label="seeds" if i == 0 else None)
    ax.axhline(random_mean, color="black", ls=":", lw=1, label="random")
    ax.axhline(GOAL * random_mean, color="black", ls="--", lw=1, label=f"{GOAL:g}x random")
    ax.axhspan(*PLATEAU, color="grey", alpha=0.15, lw=0, label="plateau")
    ax.set_xticks(range(len(groups)), [f"{objective}\n{behavior}\n{_background_name(bg)}\n{policy} policy"
                                       for objective, behavior, bg, policy in groups], fontsize=7)
    ax.set_ylabel(f"final evaluation return ({TASK})")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    if title:
        fig.suptitle(_title(title, width), fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
