"""`btrl-report` (`make figures`): every results table in README.md and docs/*.md, and every figure they show,
regenerated from `results/`, so a number on a page cannot drift from its data.

A generated table sits between two comments in the Markdown:

    <!-- table: learn_check rows=v3_best_clean policy=sample -->
    | ... |
    <!-- /table -->

`btrl-report` rewrites what lies between them; `btrl-report --check` only compares and exits 1 naming every
table that differs (a test runs it). Figures are the `figures/<name>.png` images the pages show; each name
is resolved by `figure_maker` (a learn-check row's curves or finals, the representation benchmark at an
update count, the observations of the six tasks).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import struct
import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from btrl.analysis import headline, learncheck, representation
from btrl.analysis import results as results_io
from btrl.analysis.runs import project_root

MARKER = re.compile(r"<!-- table: (?P<name>[a-z_0-9]+)(?P<args>[^>]*?) -->\n(?P<body>.*?)<!-- /table -->",
                    re.DOTALL)
FIGURE_REF = re.compile(r"figures/(?P<name>[A-Za-z0-9_.\-]+\.png)")


# --------------------------------------------------------------------------------------------- data
class Results:
    """The results folder, each study file read once; `read` collects the names of the studies asked for (a figure's
    stamp names those it was drawn from)."""

    def __init__(self, directory: str | Path | None = None) -> None:
        self.directory = results_io.results_dir(directory)
        self._studies: dict[str, dict] = {}
        self.read: set[str] = set()

    def digest(self, name: str) -> str | None:
        """What a study file holds, in 16 hex digits (None: there is no such file)."""
        path = self.directory / f"{name}.json"
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.exists() else None

    def __getitem__(self, name: str) -> dict:
        self.read.add(name)
        if name not in self._studies:
            self._studies[name] = results_io.load(name, self.directory)
        return self._studies[name]

    def random_mean(self, background: str, task: str = learncheck.TASK) -> float:
        return float(learncheck.random_entry(self["random_baseline"], task, background)["mean"])


def _split(value: str | None) -> list[str]:
    return [v for v in (value or "").split(",") if v]


def parse_args_text(text: str) -> dict[str, str]:
    """`key=value key2=a,b` → {"key": "value", "key2": "a,b"}."""
    args = {}
    for item in text.split():
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"table argument {item!r} is not key=value")
        args[key] = value
    return args


def _fmt(x: float, digits: int = 1) -> str:
    return f"{x:.{digits}f}".replace("-", "−")


def _row_label(meta: dict, row: str) -> str:
    return f"{meta['label']} (`{row}`)"


def _bg(background: str) -> str:
    return "clean" if background == "none" else f"natural ({background})"


# ------------------------------------------------------------------------------------------- tables
def _lc_runs(res: Results, name: str, policy: str = "", seeds: str = "") -> list[dict]:
    """The runs of learn-check row `name`, of one evaluation policy and some seeds if given; never none."""
    if name not in res["learn_check"]["rows"]:
        raise ValueError(f"no learn_check row {name!r} in results/learn_check.json")
    wanted = {int(s) for s in _split(seeds)}
    runs = [r for r in res["learn_check"]["runs"] if r["row"] == name and (not policy or r["policy"] == policy)
            and (not wanted or r["seed"] in wanted)]
    if not runs:
        raise ValueError(f"learn_check row {name!r} has no runs" + (f" of policy {policy}" if policy else "")
                         + (f" of seeds {seeds}" if seeds else ""))
    return runs


def table_learn_check(res: Results, rows: str = "", policy: str = "", seeds: str = "") -> str:
    """One line per learn-check row × objective × behaviour × background × evaluation policy: finals per seed,
    their mean with its 95% stratified-bootstrap interval, × random, seeds at the goal and the plateau share."""
    data = res["learn_check"]
    names = _split(rows) or list(data["rows"])
    lines = ["| setting | objective, behaviour | background | evaluation | finals per seed (seeds) "
             "| mean [95% CI] | × random | seeds ≥ goal | on the plateau | CPU, precision |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        meta = data["rows"][name]
        runs = _lc_runs(res, name, policy, seeds)
        for (objective, behavior, background, pol), group in learncheck.groups_of(runs).items():
            random_mean = res.random_mean(background)
            s = learncheck.summarize(group, random_mean)
            finals = ", ".join(_fmt(f) for f in s["finals"])
            seed_list = ", ".join(str(x) for x in s["seeds"])
            low, high = s["mean"]["ci95"]
            lines.append(
                f"| {_row_label(meta, name)} | `{objective}`, `{behavior}` | {_bg(background)} | {pol} "
                f"| {finals} ({seed_list}) | {_fmt(s['mean']['return'])} [{_fmt(low)}, {_fmt(high)}] "
                f"| {s['mean']['ratio_to_random']:.2f} | {s['seeds_passed']} / {len(group)} "
                f"| {100 * s['plateau_share']:.0f}% | {meta['cpu']}, {meta['precision']} |")
    return "\n".join(lines)


def table_learn_check_evals(res: Results, rows: str = "", policy: str = "") -> str:
    """Every evaluation of every seed of the given rows (the curves' data), with the final it gives."""
    data = res["learn_check"]
    names = _split(rows) or list(data["rows"])
    lines = ["| setting | objective, behaviour | background | evaluation | seed | evaluations (env steps in "
             "thousands: return) | final |", "|---|---|---|---|---|---|---|"]
    for name in names:
        meta = data["rows"][name]
        for run in [r for r in data["runs"] if r["row"] == name and (not policy or r["policy"] == policy)]:
            evals = ", ".join(f"{s // 1000}k: {v:.0f}" for s, v in zip(run["eval_steps"], run["evals"]))
            lines.append(f"| {_row_label(meta, name)} | `{run['objective']}`, `{run['behavior']}` "
                         f"| {_bg(run['background'])} | {run['policy']} | {run['seed']} | {evals} "
                         f"| {_fmt(learncheck.final(run['evals']))} |")
    return "\n".join(lines)


def _evals_per_seed(group: list[dict]) -> str:
    """`s0: 73, 76, … · s1: …`, each seed's evaluations on the group's common steps (– where one is missing)."""
    _, values = learncheck.curve_matrix(group)
    return " · ".join(f"s{run['seed']}: " + ", ".join("–" if np.isnan(v) else f"{v:.0f}" for v in row)
                      for run, row in zip(group, values))


def _upright(group: list[dict]) -> str:
    """The replay's share of upright-pole steps per 10k env steps, mean over the seeds that logged it."""
    shares = [r["replay_upright"] for r in group if r.get("replay_upright")]
    if not shares:
        return "–"
    width = min(len(x) for x in shares)
    return ", ".join(f"{v:.2f}" for v in np.mean([x[:width] for x in shares], axis=0))


def table_learn_check_seeds(res: Results, rows: str = "", policy: str = "", seeds: str = "") -> str:
    """Per row × objective × behaviour × background × policy: the seeds' evaluations, finals, mean, IQM, plateau."""
    data = res["learn_check"]
    names = _split(rows) or list(data["rows"])
    groups = [(name, key, group) for name in names
              for key, group in learncheck.groups_of(_lc_runs(res, name, policy, seeds)).items()]
    upright = any(r.get("replay_upright") for _, _, group in groups for r in group)
    lines = ["| setting | objective, behaviour | background | evaluation | evaluations at 5k, 10k, … per seed "
             "| finals | mean [95% CI] | IQM | × random | seeds ≥ goal | on the plateau | seeds ending on it |"
             + (" replay upright per 10k (mean) |" if upright else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if upright else "")]
    for name, (objective, behavior, background, pol), group in groups:
        s = learncheck.summarize(group, res.random_mean(background))
        low, high = s["mean"]["ci95"]
        lines.append(f"| {_row_label(data['rows'][name], name)} | `{objective}`, `{behavior}` | {_bg(background)} "
                     f"| {pol} | {_evals_per_seed(group)} | {', '.join(_fmt(f) for f in s['finals'])} "
                     f"| {_fmt(s['mean']['return'])} [{_fmt(low)}, {_fmt(high)}] | {_fmt(s['iqm']['return'])} "
                     f"| {s['mean']['ratio_to_random']:.2f} | {s['seeds_passed']} / {len(group)} "
                     f"| {100 * s['plateau_share']:.0f}% | {s['seeds_ending_on_plateau']} |"
                     + (f" {_upright(group)} |" if upright else ""))
    return "\n".join(lines)


def table_learn_check_improvement(res: Results, rows: str = "", policy: str = "", first: str = "") -> str:
    """rliable's probability of improvement between the learn-check groups of `rows` (row × objective × behaviour ×
    background × policy): P(a seed of X ends above a seed of Y) from their finals, with its 95% stratified-bootstrap
    interval, one line per pair, X the group listed first (`first`: the groups of these objectives first)."""
    from btrl.analysis.stats import probability_of_improvement

    data = res["learn_check"]
    groups = [(name, key, group) for name in _split(rows) or list(data["rows"])
              for key, group in learncheck.groups_of(_lc_runs(res, name, policy)).items()]
    leading = _split(first)
    groups.sort(key=lambda g: leading.index(g[1][0]) if g[1][0] in leading else len(leading))  # stable
    if len(groups) < 2:
        raise ValueError(f"learn_check_improvement needs two groups; rows {rows!r} give {len(groups)}")

    def label(name: str, key: tuple) -> str:
        objective, behavior, background, pol = key
        return f"`{objective}`, `{behavior}`, {_bg(background)}, {pol} (`{name}`)"

    lines = ["| X | Y | finals of X | finals of Y | P(X > Y) [95% CI] |", "|---|---|---|---|---|"]
    for i, (name_x, key_x, x) in enumerate(groups):
        for name_y, key_y, y in groups[i + 1:]:
            fx, fy = ([learncheck.final(r["evals"]) for r in g] for g in (x, y))
            point, low, high = probability_of_improvement({learncheck.TASK: fx}, {learncheck.TASK: fy})
            lines.append(f"| {label(name_x, key_x)} | {label(name_y, key_y)} | {', '.join(_fmt(f, 2) for f in fx)} "
                         f"| {', '.join(_fmt(f, 2) for f in fy)} | {point:.2f} [{low:.2f}, {high:.2f}] |")
    return "\n".join(lines)


def table_learn_check_policies(res: Results, rows: str = "", seeds: str = "") -> str:
    """Rows evaluated both ways: finals, mean [95% CI] and goal of the policy sample and of the actor's mean."""
    data = res["learn_check"]
    lines = ["| setting | objective, behaviour | background | sampled evaluations at 5k, 10k, … per seed "
             "| finals, sampled | mean [95% CI], sampled | finals, mean policy | mean [95% CI], mean policy "
             "| × random (sampled / mean) | seeds ≥ goal (sampled / mean) | on the plateau (sampled / mean) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in _split(rows) or list(data["rows"]):
        by_key: dict[tuple, dict[str, list[dict]]] = {}
        for key, group in learncheck.groups_of(_lc_runs(res, name, seeds=seeds)).items():
            by_key.setdefault(key[:3], {})[key[3]] = group
        for (objective, behavior, background), policies in by_key.items():
            random_mean = res.random_mean(background)
            stats = [learncheck.summarize(policies[p], random_mean) if p in policies else None
                     for p in ("sample", "mean")]
            finals = ["–" if s is None else ", ".join(_fmt(f) for f in s["finals"]) for s in stats]
            means = ["–" if s is None else f"{_fmt(s['mean']['return'])} [{_fmt(s['mean']['ci95'][0])}, "
                     f"{_fmt(s['mean']['ci95'][1])}]" for s in stats]
            ratio = " / ".join("–" if s is None else f"{s['mean']['ratio_to_random']:.2f}" for s in stats)
            passed = " / ".join("–" if s is None else str(s["seeds_passed"]) for s in stats)
            plateau = " / ".join("–" if s is None else f"{100 * s['plateau_share']:.0f}%" for s in stats)
            seeds_run = len(next(iter(policies.values())))
            evals = _evals_per_seed(policies["sample"]) if "sample" in policies else "–"
            lines.append(f"| {_row_label(data['rows'][name], name)} | `{objective}`, `{behavior}` "
                         f"| {_bg(background)} | {evals} | {finals[0]} | {means[0]} | {finals[1]} | {means[1]} "
                         f"| {ratio} | {passed} of {seeds_run} | {plateau} |")
    return "\n".join(lines)


def _split_of(row: dict) -> str:
    """The videos a checkpoint_evals row played: "eval" (held out) or "train"; older rows are all "eval"."""
    return row.get("split", "eval")


def table_checkpoint_evals(res: Results, rows: str = "") -> str:
    """Checkpoints replayed by btrl-eval on fresh episodes: per seed and policy, the mean ± std of the returns; a
    setting's label on its first row only."""
    data = res["checkpoint_evals"]
    names = _split(rows) or list(dict.fromkeys(r["row"] for r in data["rows"]))
    goal = learncheck.GOAL * res.random_mean("none")
    chosen = [r for r in data["rows"] if r["row"] in names]
    # Which videos, only where some run was also replayed on its training videos (the held-out ones otherwise);
    # which run, only where a row's seed has several (two objectives, say).
    splits = any(_split_of(r) != "eval" for r in chosen)
    runs = len({(r["row"], r["seed"], r["run"]) for r in chosen}) > len({(r["row"], r["seed"]) for r in chosen})
    lines = ["| setting | " + ("run | " if runs else "") + "seed | policy | " + ("videos | " if splits else "")
             + "env step | episodes (eval seed) | return, mean ± std | ≥ goal |",
             "|---|---|---|---|---|---|---|" + ("---|" if splits else "") + ("---|" if runs else "")]
    labels = res["learn_check"]["rows"]
    for name in names:
        ordered = sorted((r for r in chosen if r["row"] == name),
                         key=lambda r: (r["seed"], r["run"], r["policy"], _split_of(r) != "eval"))
        for i, r in enumerate(ordered):
            returns = np.asarray(r["returns"], float)
            videos = ("held-out | " if _split_of(r) == "eval" else "training | ") if splits else ""
            passed = "yes" if returns.mean() >= goal else "no"
            run = f"`{Path(r['run']).name}` | " if runs else ""
            setting = _row_label(labels[name], name) if i == 0 else ""  # a setting's long label once, on its first row
            lines.append(f"| {setting} | {run}{r['seed']} | {r['policy']} | {videos}"
                         f"{r['env_step'] // 1000}k | {len(returns)} ({r['eval_seed']}) "
                         f"| {_fmt(returns.mean())} ± {_fmt(returns.std())} | {passed} |")
    return "\n".join(lines)


def table_random_baseline(res: Results) -> str:
    """The random policy's return per task and background, and the learn check's goal from it."""
    lines = ["| task | background | episodes | return, mean ± std | 95% CI | goal (3× random) |",
             "|---|---|---|---|---|---|"]
    for key, e in res["random_baseline"].items():
        if key == "schema":
            continue
        task, background = key.split("|")[:2]
        lines.append(f"| {task} | {_bg(background)} | {e['episodes']} | {_fmt(e['mean'])} ± {_fmt(e['std'])} "
                     f"| {_fmt(e['ci95'][0])}–{_fmt(e['ci95'][1])} | {_fmt(learncheck.GOAL * e['mean'])} |")
    return "\n".join(lines)


def _repr_rows(res: Results, updates: str, data: str | None = "random") -> list[dict]:
    """The benchmark's rows at the given update counts on one probe dataset (`random`, `policy:<run>`; None: every
    one), with the model-free controls (updates 0) of their tasks on the same datasets."""
    wanted = {int(u) for u in _split(updates)}
    rows = [r for r in res["representation"]["rows"] if r.get("updates") in wanted
            and not representation.is_ablation(r)  # the ablations have their own table and figure
            and data in (None, representation.data_of(r))]
    pairs = {(r["task"], representation.data_of(r)) for r in rows}
    return rows + [r for r in res["representation"]["rows"] if r.get("updates") == 0
                   and (r["task"], representation.data_of(r)) in pairs]


def _curve_rows(res: Results, task: str, background: str) -> list[dict]:
    """One task x background's rows for its R²-against-updates figure: every variant probed at more than one update
    count (or only past 500), `none` as the floor, and the action controls."""
    rows = [r for r in res["representation"]["rows"] if (r["task"], r["background"]) == (task, background)
            and not representation.is_ablation(r)]
    counts: dict[tuple[str, str], set[int]] = {}  # per probe dataset: its panel
    for r in rows:
        counts.setdefault((representation.data_of(r), r["variant"]), set()).add(int(r.get("updates") or 0))
    keep = {k for k, n in counts.items() if len(n) > 1 or max(n) > 500}
    return [r for r in rows if (representation.data_of(r), r["variant"]) in keep or r["variant"] == "none"
            or representation.is_control(r["variant"])]


def table_representation(res: Results, updates: str = "500", variants: str = "", controls: str = "no") -> str:
    """The benchmark's main table (state, state@15, reward, leakage R², clean and natural) at an update count;
    controls=yes adds each row's state R² minus the best action-history control's on the same data."""
    if controls not in ("yes", "no"):
        raise ValueError(f"controls must be yes or no, got {controls!r}")
    rows = _repr_rows(res, updates)
    if variants:  # in the order given
        order = {v: i for i, v in enumerate(_split(variants))}
        rows = sorted((r for r in rows if r["variant"] in order), key=lambda r: order[r["variant"]])
    return representation.table(rows, against_controls=controls == "yes")


def table_representation_ablation(res: Results, updates: str = "2000") -> str:
    """The report's BTRL ablations read on the latent: state R² per key x value x task x background x reward scale
    x probe dataset at an update count, `none` of the same setting beside it, the best action control on the same
    data, the leakage of both, the report's finding on its best value."""
    return representation.ablation_table(res["representation"]["rows"], int(updates))


def table_representation_coverage(res: Results, updates: str = "500") -> str:
    """The probe data's spread: the test targets' per-dimension std per task and background."""
    return representation.coverage([r for r in _repr_rows(res, updates, data=None) if r.get("updates")])


def table_representation_natural(res: Results, updates: str = "2000", task: str = "cartpole_swingup",
                                 background: str = "builtin", data: str = "random") -> str:
    """One background's rows at an update count, on one probe dataset (`random` actions or `policy:<run>`):
    state on eval and on training videos, state@15, reward, leakage; mean over seeds with min–max."""
    summary = {(s["variant"], s["target"]): s for s in representation.summarize(
        [r for r in res["representation"]["rows"] if r.get("updates") == int(updates) and r["task"] == task
         and r["background"] == background and r.get("data", "random") == data
         and not representation.is_ablation(r)])}
    variants = list(dict.fromkeys(v for v, _ in summary))

    def cell(v: str, t: str) -> str:
        s = summary.get((v, t))
        return "–" if s is None else f"{_fmt(s['mean'], 2)} ({_fmt(s['min'], 2)}–{_fmt(s['max'], 2)})"

    lines = ["| variant | state R² (eval videos) | state R² (training videos) | state@15 R² | reward R² "
             "| leakage R² |", "|---|---|---|---|---|---|"]
    for v in variants:
        lines.append(f"| `{v}` | {cell(v, 'state')} | {cell(v, 'state_seen')} | {cell(v, 'state@15')} "
                     f"| {cell(v, 'reward')} | {cell(v, 'background')} |")
    return "\n".join(lines)


def table_representation_curve(res: Results, task: str = "cartpole_swingup", background: str = "builtin",
                               data: str = "random", target: str = "state", scale: str = "") -> str:
    """R² against world-model updates as a table: per variant probed at more than one count (at one reward scale
    if `scale` is given), a column per count, the mean over seeds with its min–max from 2 seeds, and the seeds
    per count (each seed's points from its longest run); `none*` first, the rest by name; the action-history
    controls below, flat (they have no updates)."""
    groups: dict[str, dict[int, list[float]]] = {}
    controls: dict[str, list[float]] = {}
    for r in representation.one_per_probe(res["representation"]["rows"], "curve"):
        if ((r["task"], r["background"], r["target"], representation.data_of(r)) != (task, background, target, data)
                or r.get("r2_mean") is None or representation.is_ablation(r)):
            continue
        if representation.is_control(r["variant"]):
            controls.setdefault(r["variant"], []).append(r["r2_mean"])
        elif r.get("updates") and (not scale or representation.reward_scale_of(r) == float(scale)):
            groups.setdefault(r["variant"], {}).setdefault(int(r["updates"]), []).append(r["r2_mean"])
    # The floor (`none`, `none_r100`, ...) first, then by name: the same order on every dataset and target.
    order = sorted(groups, key=lambda v: (not representation.is_floor(v), v))
    groups = {v: groups[v] for v in order if len(groups[v]) > 1}
    if not groups:
        raise ValueError(f"no {target} rows probed at more than one update count for {task}, {background}, {data}"
                         + (f", reward scale {scale}" if scale else ""))
    counts = sorted({n for by_count in groups.values() for n in by_count})

    def cell(x: list[float] | None) -> str:
        if not x:
            return "–"
        mean = _fmt(float(np.mean(x)), 2)
        return mean if len(x) == 1 else f"{mean} ({_fmt(min(x), 2)}–{_fmt(max(x), 2)})"

    lines = ["| variant | " + " | ".join(f"{n} updates" for n in counts) + " | seeds |",
             "|---|" + "---|" * len(counts) + "---|"]
    for v, by_count in groups.items():
        seeds = [len(by_count.get(n, [])) for n in counts]
        seeds_text = str(seeds[0]) if len(set(seeds)) == 1 else ", ".join(str(k) if k else "–" for k in seeds)
        lines.append(f"| `{v}` | " + " | ".join(cell(by_count.get(n)) for n in counts) + f" | {seeds_text} |")
    for v, x in sorted(controls.items()):
        lines.append(f"| `{v}` (no model) | " + " | ".join(cell(x) for _ in counts) + f" | {len(x)} |")
    return "\n".join(lines)


def table_background_contrast(res: Results) -> str:
    """Mean CIELAB ΔE between the agent's pixels and the footage behind them, per video and task, and in
    brackets the share of agent pixels under ΔE 10 (reads as the same colour)."""
    rows = res["background_contrast"]["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    videos = list(dict.fromkeys((r["video"], r["split"]) for r in rows))
    cell = {(r["task"], r["video"]): r for r in rows}
    lines = ["| video | split | " + " | ".join(tasks) + " |", "|---|---|" + "---|" * len(tasks)]
    for video, split in videos:
        name = "clean (the render's own background)" if video == "clean" else video
        cells = []
        for t in tasks:
            r = cell.get((t, video))
            cells.append("–" if r is None else f"{r['mean_delta_e']:.0f} ({100 * r['hidden_share']:.0f}%)")
        lines.append(f"| {name} | {'–' if split == '-' else split} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _machine_speed_rows(res: Results, prefix: str, machine: str | None, exclude: str = "") -> list[dict]:
    """speed.json's rows named `prefix`* (none of `exclude`'s prefixes) measured on `machine` (underscores read as
    spaces: `machine=AMX_Xeon`; None: any). Rows of one name from two machines need `machine` to pick one."""
    want = None if machine is None else machine.replace("_", " ")
    skip = tuple(_split(exclude))
    rows = [r for r in res["speed"]["rows"] if r["name"].startswith(prefix)
            and not (skip and r["name"].startswith(skip)) and (want is None or r.get("machine") == want)]
    seen: dict[str, str | None] = {}
    for r in rows:
        if r["name"] in seen:
            raise ValueError(f"results/speed.json has {r['name']} from {seen[r['name']]!r} and "
                             f"{r.get('machine')!r}: give the table machine=<one of them>")
        seen[r["name"]] = r.get("machine")
    return rows


def table_speed(res: Results, prefix: str = "update/", exclude: str = "", machine: str | None = None) -> str:
    """Benchmark rows whose name starts with `prefix` (and with none of `exclude`'s prefixes), of `machine`:
    median, min–max, and the ratio to their baseline."""
    lines = ["| row | median | min–max | unit | ratio to baseline (min–max) | baseline |",
             "|---|---|---|---|---|---|"]
    for r in _machine_speed_rows(res, prefix, machine, exclude):
        digits = 3 if r["median"] < 10 else 1
        ratio = "1" if r.get("baseline") is None else f"{r['ratio']:.3g}"
        if r.get("ratio_min") is not None and r.get("baseline") is not None:
            ratio += f" ({r['ratio_min']:.2f}–{r['ratio_max']:.2f})"
        lines.append(f"| {r['name']} | {r['median']:.{digits}f} | {r['min']:.{digits}f}–{r['max']:.{digits}f} "
                     f"| {r['unit']} | {ratio} | {r.get('baseline') or '–'} |")
    return "\n".join(lines)


def _speed_rows(res: Results, prefix: str, machine: str | None = None) -> dict[str, dict]:
    rows = {r["name"]: r for r in _machine_speed_rows(res, prefix, machine)}
    if not rows:
        raise ValueError(f"no rows named {prefix}* in results/speed.json"
                         + ("" if machine is None else f" from machine {machine.replace('_', ' ')!r}"))
    return rows


def _ratio(r: dict | None) -> str:
    if r is None or r.get("ratio") is None:
        return "–"
    spread = f" ({r['ratio_min']:.2f}–{r['ratio_max']:.2f})" if r.get("ratio_min") is not None else ""
    return f"{r['ratio']:.2f}{spread}"


def table_speed_threads(res: Results, prefix: str = "update/cpu/", machine: str | None = None) -> str:
    """The `experiment=cpu` update at 1 and 2 torch threads side by side (rows `<prefix><variant>/<n>t`)."""
    rows = _speed_rows(res, prefix, machine)
    variants = list(dict.fromkeys(name.rsplit("/", 1)[0] for name in rows))
    lines = ["| row | 1 thread: s / update | ratio to plain (min–max) | 2 threads: s / update "
             "| ratio to plain (min–max) |", "|---|---|---|---|---|"]
    for v in variants:
        cells = []
        for threads in ("1t", "2t"):
            r = rows.get(f"{v}/{threads}")
            cells += ["–" if r is None else f"{r['median']:.3f}", "1" if r and r.get("baseline") is None
                      else _ratio(r)]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_speed_model(res: Results, prefix: str = "model/", machine: str | None = None) -> str:
    """The world-model update per size (rows `<prefix><size>/<objective>`), as a ratio to Dreamer's."""
    rows = _speed_rows(res, prefix, machine)
    keys = [name.removeprefix(prefix).split("/") for name in rows]
    sizes, objectives = list(dict.fromkeys(k[0] for k in keys)), list(dict.fromkeys(k[1] for k in keys))
    lines = ["| size | " + " | ".join(f"{o}: s / update" for o in objectives) + " |",
             "|---|" + "---|" * len(objectives)]
    for size in sizes:
        cells = []
        for o in objectives:
            r = rows.get(f"{prefix}{size}/{o}")
            ratio = "" if r is None or r.get("baseline") is None else f" = {_ratio(r).replace(' ', '× ', 1)}"
            cells.append("–" if r is None else f"{r['median']:.2f} s{ratio}")
        lines.append(f"| {size} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_speed_env(res: Results, prefix: str = "env/", machine: str | None = None) -> str:
    """Agent frames/s per task: clean, natural and dm_control's default render, with their ratios."""
    rows = _speed_rows(res, prefix, machine)
    tasks = list(dict.fromkeys(name.removeprefix(prefix).split("/")[0] for name in rows))
    lines = ["| task | clean frames/s | natural frames/s | natural / clean (min–max) "
             "| dm_control default frames/s | clean / default (min–max) |", "|---|---|---|---|---|---|"]
    for t in tasks:
        clean, natural = rows.get(f"{prefix}{t}/clean"), rows.get(f"{prefix}{t}")
        plain = rows.get(f"{prefix}{t}/dm_control_default")
        fps = ["–" if r is None else f"{r['median']:.{0 if r['median'] >= 100 else 1}f}"
               for r in (clean, natural, plain)]
        lines.append(f"| {t} | {fps[0]} | {fps[1]} | {_ratio(natural)} | {fps[2]} | {_ratio(clean)} |")
    return "\n".join(lines)


def table_speed_world_model(res: Results, prefix: str = "update/cpu_best/", machine: str | None = None) -> str:
    """The full update per world model (rows `<prefix><variant>[/<model>]/<n>t` of `bench_all.py --cpu-models`):
    what ran (model, behaviour, batch, precision, threads, machine, repeats), seconds, and the ratio to the
    preset's own model: of the medians, and the median of the per-repeat ratios (each pair timed back to back)."""
    rows = _speed_rows(res, prefix, machine)
    lines = ["| row | model | behaviour | batch | precision | threads | machine | repeats | s / update (min–max) "
             "| ratio of medians (min–max) | per-repeat ratio (min–max) |", "|---" * 11 + "|"]
    for r in rows.values():
        paired = "1" if r.get("baseline") is None else "–" if r.get("ratio_paired") is None else (
            f"{r['ratio_paired']:.2f} ({r['ratio_paired_min']:.2f}–{r['ratio_paired_max']:.2f})")
        precision = "float32" if r.get("precision") == "32" else r.get("precision", "–")
        lines.append(f"| {r['name']} | {r.get('size', '–')} | {r.get('behavior', '–')} "
                     f"| {r.get('batch', '–').replace('x', ' × ')} | {precision} | {r.get('threads', '–')} "
                     f"| {r.get('machine', '–')} | {r['n']} | {r['median']:.2f} ({r['min']:.2f}–{r['max']:.2f}) "
                     f"| {'1' if r.get('baseline') is None else _ratio(r)} | {paired} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ probe studies
def _study(res: Results, file: str, study: str) -> dict:
    """A study of results/<file>.json by name, with or without the file's prefix (`v3_clean`)."""
    studies = res[file]["studies"]
    for s in studies:
        if s["name"] in (study, f"{file}_{study}"):
            return s
    raise ValueError(f"no study {study!r} in results/{file}.json (have: {', '.join(s['name'] for s in studies)})")


def _entries(study: dict) -> list[tuple[str, dict]]:
    """A probe study's runs as (label, entry): the entry's label, the note beside its run_dir, or its seed."""
    found = study.get("reports") or study.get("runs") or []
    out = []
    for entry in (found.values() if isinstance(found, dict) else found):
        path, _, note = entry["run_dir"].partition(" (")
        seed = re.search(r"_s(\d+)$", path)
        label = entry.get("label") or note.rstrip(")") or (f"seed {seed[1]}" if seed else path)
        out.append((label, entry))
    return out


def _swingup_cells(ep: dict) -> list[str]:
    """One swing-up-probe episode: return, 15-step sums, upright share, critic split, pre-tanh mean, at the bound."""
    upright, other = ep["value_upright"], ep["value_other"]
    p = ep.get("pre_tanh_mean_percentiles")
    return [f"{_fmt(ep['return'])} / {_fmt(ep['predicted_return'])}",
            f"{_fmt(ep['open_loop_real'])} / {_fmt(ep['open_loop_predicted'])} ({_fmt(ep['open_loop_corr'], 2)})",
            f"{100 * ep['upright_share']:.0f}%",
            f"{'–' if np.isnan(upright) else _fmt(upright, 2)} / {_fmt(other, 2)}",
            "–" if p is None else " / ".join(_fmt(p[k], 2) for k in ("p5", "p50", "p95")),
            "–" if "saturated_share" not in ep else f"{100 * ep['saturated_share']:.0f}%"]


def table_swingup_probe(res: Results, study: str = "v3_clean") -> str:
    """`benchmarks/swingup_probe.py`: per run and policy played, what the world model and critic believe."""
    entries = _entries(_study(res, "swingup_probe", study))
    actor = any("pre_tanh_mean_percentiles" in ep for _, e in entries for eps in e["results"].values() for ep in eps)
    columns = 6 if actor else 4
    lines = ["| run | env step | policy played | return: real / predicted | 15-step sums: real / predicted "
             "(correlation) | upright share | critic: upright / other |"
             + (" actor's pre-tanh mean p5 / p50 / p95 | mean at the bound |" if actor else ""),
             "|---|---|---|" + "---|" * columns]
    for label, e in entries:
        for policy, eps in e["results"].items():
            cells = list(zip(*(_swingup_cells(ep) for ep in eps)))[:columns]
            lines.append(f"| {label} | {e['env_step'] // 1000}k | "
                         f"{'scripted swing-up' if policy == 'swingup' else 'its own'} | "
                         + " | ".join(", ".join(c) for c in cells) + " |")
    return "\n".join(lines)


def table_critic_probe(res: Results, study: str = "v3_lr_end") -> str:
    """`benchmarks/critic_probe.py`: per run and episode, the critic, its λ-target and imagined vs real sums."""
    entries = _entries(_study(res, "critic_probe", study))
    horizons = sorted({int(k.split("@")[1]) for _, e in entries for ep in e["results"] for k in ep
                       if k.startswith("real@")})
    lines = ["| run | episode return | critic / λ-target / distribution mean | real discounted return | "
             + " | ".join(f"imagined / real, {h} steps" for h in horizons) + " |",
             "|---|---|---|---|" + "---|" * len(horizons)]
    for label, e in entries:
        for ep in e["results"]:
            sums = [f"{_fmt(ep[f'imagined@{h}'])} / {_fmt(ep[f'real@{h}'])}" for h in horizons]
            lines.append(f"| {label} | {_fmt(ep['return'])} | {_fmt(ep['critic'])} / {_fmt(ep['lambda_target'])} / "
                         f"{_fmt(ep['critic_distribution_mean'])} | {_fmt(ep['real_return'])} | "
                         + " | ".join(sums) + " |")
    return "\n".join(lines)


def table_reward_probe(res: Results, study: str = "clean_cartpole") -> str:
    """`benchmarks/reward_probe.py`: per objective and call, when the reward head beat the batch mean's error."""
    s = _study(res, "reward_probe", study)
    lines = ["| objective | call (batch draw) | learned at (update) | best ratio | last ratio (update) | minutes |",
             "|---|---|---|---|---|---|"]
    for r in s["results"]:
        last = r["history"][-1]["update"]
        lines.append(f"| `{r['objective']}` | {r.get('call', '–')} | {r['learned_at'] or '–'} "
                     f"| {r['best_ratio']:.2f} | {r['final_ratio']:.2f} ({last}) | {r['seconds'] / 60:.0f} |")
    return "\n".join(lines)


_RUN_NAME = re.compile(r"(?P<objective>[a-z_0-9]+?)_(?P<behavior>dreamer_v[13])_(?P<background>[a-z]+)_s(?P<seed>\d+)$")


def _latent_rows(study: dict) -> list[dict]:
    """A latent-probe study as rows of objective, background, seed and `<policy>/<target>` R²."""
    if "rows" in study:
        return study["rows"]
    rows = []
    for entry in study["runs"].values():
        name = _RUN_NAME.search(entry["run_dir"])
        if name is None:
            raise ValueError(f"latent probe run {entry['run_dir']!r} is not <objective>_<behaviour>_<bg>_s<seed>")
        row = {"objective": name["objective"], "background": "natural" if entry["background"] != "none" else "clean",
               "seed": int(name["seed"])}
        for policy, targets in entry["results"].items():
            row.update({f"{policy}/{t}": v.get("r2_mean") for t, v in targets.items()})
        rows.append(row)
    return rows


def table_latent_probes(res: Results, study: str = "probe_50k") -> str:
    """`btrl-probe` on learn-check checkpoints: R² of state, state@15, reward, background (own / random policy)."""
    targets = [("state", "state"), ("state@15", "state@15 (prior, open loop)"), ("reward", "reward"),
               ("background", "background (leakage)")]
    lines = ["| objective | background | seed | " + " | ".join(t for _, t in targets) + " |",
             "|---|---|---|" + "---|" * len(targets)]
    for r in _latent_rows(_study(res, "latent_probes", study)):
        cells = []
        for target, _ in targets:
            pair = [r.get(f"{policy}/{target}") for policy in ("actor", "random")]
            cells.append("–" if all(v is None for v in pair) else
                         " / ".join("–" if v is None else _fmt(v, 2) for v in pair))
        lines.append(f"| `{r['objective']}` | {r['background']} | {r['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TABLES: dict[str, Callable[..., str]] = {
    "learn_check": table_learn_check,
    "learn_check_evals": table_learn_check_evals,
    "learn_check_improvement": table_learn_check_improvement,
    "checkpoint_evals": table_checkpoint_evals,
    "random_baseline": table_random_baseline,
    "representation": table_representation,
    "representation_ablation": table_representation_ablation,
    "representation_coverage": table_representation_coverage,
    "representation_natural": table_representation_natural,
    "representation_curve": table_representation_curve,
    "background_contrast": table_background_contrast,
    "speed": table_speed,
    "speed_threads": table_speed_threads,
    "speed_model": table_speed_model,
    "speed_env": table_speed_env,
    "speed_world_model": table_speed_world_model,
    "learn_check_seeds": table_learn_check_seeds,
    "learn_check_policies": table_learn_check_policies,
    "swingup_probe": table_swingup_probe,
    "critic_probe": table_critic_probe,
    "reward_probe": table_reward_probe,
    "latent_probes": table_latent_probes,
    # The README's: which preset to run and the results at a glance (their words live in headline.py).
    "presets": headline.table_presets,
    "headline": headline.table_headline,
    "old_discount": headline.table_old_discount,
}


def render_table(res: Results, name: str, args_text: str = "") -> str:
    if name not in TABLES:
        raise ValueError(f"unknown table {name!r}; valid: {', '.join(TABLES)}")
    return TABLES[name](res, **parse_args_text(args_text)).rstrip("\n") + "\n"


def render_page(text: str, res: Results) -> str:
    """The page with every generated table rewritten from the data."""
    def replace(match: re.Match) -> str:
        body = render_table(res, match["name"], match["args"])
        return f"<!-- table: {match['name']}{match['args']} -->\n{body}<!-- /table -->"
    return MARKER.sub(replace, text)


# ------------------------------------------------------------------------------------------ figures
def figure_maker(name: str, res: Results) -> Callable[[Path], None]:
    """What draws `figures/<name>`: learn_check_<row>.png (curves), learn_check_<row>_finals.png,
    representation_<updates>.png, representation_curves_<task>_<background>.png (R² against updates),
    representation_ablation_<updates>.png (the report's BTRL ablations on the latent), observations.png."""
    stem = name.removesuffix(".png")
    if stem.startswith("learn_check_"):
        rows = res["learn_check"]["rows"]
        row, finals = stem.removeprefix("learn_check_"), False
        if row.endswith("_finals"):
            row, finals = row.removesuffix("_finals"), True
        if row not in rows:
            raise ValueError(f"figure {name}: no learn-check row {row!r} in results/learn_check.json")
        runs = [r for r in res["learn_check"]["runs"] if r["row"] == row]
        random_mean = res.random_mean(runs[0]["background"])
        draw = learncheck.plot_finals if finals else learncheck.plot_curves
        return lambda path: draw(runs, random_mean, path, title=f"{rows[row]['label']} ({row})")
    if stem.startswith("representation_curves_"):
        # <task>_<background>, matched against the pairs the rows have (a background folder may hold "_")
        pairs = {f"{r['task']}_{r['background']}": (r["task"], r["background"]) for r in res["representation"]["rows"]}
        rest = stem.removeprefix("representation_curves_")
        if rest not in pairs:
            raise ValueError(f"figure {name}: no representation rows of a task x background {rest!r}")
        task, background = pairs[rest]
        return lambda path: representation.plot_curves(_curve_rows(res, task, background), path, task, background)
    if stem.startswith("representation_ablation_") and stem.removeprefix("representation_ablation_").isdigit():
        n = int(stem.removeprefix("representation_ablation_"))
        if not representation.ablation_points(res["representation"]["rows"], n):
            raise ValueError(f"figure {name}: no ablation rows at {n} updates in results/representation.json")
        return lambda path: representation.plot_ablations(res["representation"]["rows"], path, n)
    if stem.startswith("representation_") and stem.removeprefix("representation_").isdigit():
        updates = stem.removeprefix("representation_")
        return lambda path: representation.plot(_repr_rows(res, updates), path)
    if stem == "observations":
        def observations(path: Path) -> None:
            from btrl.envs.preview import main as preview
            preview(["--out", str(path)])
        return observations
    raise ValueError(f"no generator for figure {name} (learn_check_<row>[_finals].png, representation_<updates>.png, "
                     "representation_curves_<task>_<background>.png, representation_ablation_<updates>.png, "
                     "observations.png)")


# A figure's stamp: a PNG text chunk naming the results files it was drawn from and a digest of each, so that
# `--check` can tell a figure older than its data without drawing it again.
STAMP_KEY = b"btrl-report"


def stamp_png(path: Path, studies: dict[str, str | None]) -> None:
    """Write `studies` (study name -> Results.digest) into the PNG at `path` as a tEXt chunk before its end."""
    data = path.read_bytes()
    text = STAMP_KEY + b"\0" + json.dumps(studies, sort_keys=True).encode()
    chunk = struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", zlib.crc32(b"tEXt" + text))
    end = data.rindex(b"IEND") - 4  # the IEND chunk starts with its 4-byte length
    path.write_bytes(data[:end] + chunk + data[end:])


def png_stamp(path: Path) -> dict[str, str | None] | None:
    """The studies a figure was drawn from, as stamp_png wrote them, or None for a figure with no stamp."""
    data = path.read_bytes()
    pos = 8  # after the PNG signature
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if kind == b"tEXt" and body.startswith(STAMP_KEY + b"\0"):
            return json.loads(body[len(STAMP_KEY) + 1:])
        pos += 12 + length
    return None


def check_figures(root: Path, res: Results) -> list[str]:
    """Figures the pages show that are missing, unstamped, or drawn from results files that have changed since."""
    stale = []
    for name in shown_figures(pages(root)):
        path = root / "docs" / "figures" / name
        stamp = png_stamp(path) if path.exists() else None
        if not path.exists():
            stale.append(f"docs/figures/{name}: missing")
        elif stamp is None:
            stale.append(f"docs/figures/{name}: no stamp (not drawn by btrl-report)")
        elif changed := [study for study, digest in stamp.items() if res.digest(study) != digest]:
            stale.append(f"docs/figures/{name}: drawn from an older {', '.join(f'results/{c}.json' for c in changed)}")
    return stale


def pages(root: Path) -> list[Path]:
    """The pages whose tables and figures are generated: README.md and docs/*.md."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def shown_figures(paths: list[Path]) -> list[str]:
    """Every figure a page shows (an image link to figures/<name>.png), each name once."""
    names: dict[str, None] = {}
    for path in paths:
        for line in path.read_text().splitlines():
            if "![" in line:
                for match in FIGURE_REF.finditer(line):
                    names.setdefault(match["name"])
    return list(names)


# --------------------------------------------------------------------------------------------- main
def check(root: Path, res: Results) -> list[str]:
    """Tables that differ from their data, as 'page: table args' lines (empty when all agree)."""
    stale = []
    for path in pages(root):
        text = path.read_text()
        for match in MARKER.finditer(text):
            if render_table(res, match["name"], match["args"]) != match["body"]:
                stale.append(f"{path.relative_to(root)}: table {match['name']}{match['args']}")
    return stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="btrl-report", description="Regenerate every results table in README.md "
                                     "and docs/*.md and every figure they show, from results/.")
    parser.add_argument("--check", action="store_true", help="only compare the pages' tables and figures with the "
                        "data; exit 1 naming those that differ")
    parser.add_argument("--figures", type=Path, default=None, help="folder for the figures (default: docs/figures)")
    parser.add_argument("--no-figures", action="store_true", help="tables only")
    parser.add_argument("--no-tables", action="store_true", help="figures only (the pages are left as they are)")
    parser.add_argument("--only", nargs="*", default=None, metavar="NAME", help="only these figures (file names)")
    parser.add_argument("--results", type=Path, default=None, help="results folder (default: results/)")
    parser.add_argument("--root", type=Path, default=None, help="project root (default: this checkout's)")
    args = parser.parse_args(argv)
    root = (args.root or project_root()).resolve()
    res = Results(args.results or root / "results")
    if args.check:
        stale, figures = check(root, res), check_figures(root, res)
        for line in stale + figures:
            print(f"btrl-report: differs from the data: {line}")
        print(f"btrl-report: {'all tables match' if not stale else f'{len(stale)} table(s) differ'}, "
              f"{'all figures match' if not figures else f'{len(figures)} figure(s) differ'} "
              "(btrl-report rewrites them)")
        return 1 if stale or figures else 0
    if args.no_figures and args.no_tables:
        parser.error("--no-figures and --no-tables together leave nothing to do")
    for path in pages(root) if not args.no_tables else ():
        text = path.read_text()
        new = render_page(text, res)
        if new != text:
            path.write_text(new)
            print(f"btrl-report: tables rewritten in {path.relative_to(root)}")
    if args.no_figures:
        return 0
    out = (args.figures or root / "docs" / "figures").resolve()
    out.mkdir(parents=True, exist_ok=True)
    names = args.only if args.only is not None else shown_figures(pages(root))
    makers, reads = {}, {}
    for name in names:  # every name resolved before anything is drawn
        res.read.clear()
        makers[name] = figure_maker(name, res)
        reads[name] = set(res.read)
    for name, make in makers.items():
        res.read.clear()
        make(out / name)
        stamp_png(out / name, {study: res.digest(study) for study in sorted(reads[name] | res.read)})
        print(f"btrl-report: {out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
