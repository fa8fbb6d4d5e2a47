"""The representation benchmark's report: its tables and figure, from its rows (results/representation.json).

A row is one probe of one world model: variant x task x background x seed x target at an update count, on
one probe dataset (`data`: `random`, the held random actions, or `policy:<run>`, a trained run's actor; rows
without it are `random`), with `r2_mean` (R² averaged over the target's dimensions), per-dim R², the penalty and
the targets' spread. The benchmark (`benchmarks/bench_repr.py`) prints these tables after a run; `btrl-report`
writes them into the docs. Rows of different datasets are never averaged together: a policy dataset's rows
show as `<variant> (policy:<run>)`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DIVERGED_LOSS = 1e8  # mean world-model loss of the last 20 updates above this (or non-finite): diverged
CONTROL_STYLES = ("--", ":", "-.", (0, (5, 1)), (0, (1, 3)), (0, (3, 1, 1, 1)))  # actions@W reference lines


def data_of(row: dict) -> str:
    """The probe dataset of a row: `random` (held random actions; rows from before the field) or `policy:<run>`."""
    return row.get("data", "random")


def _override_dict(row: dict) -> dict[str, str]:
    return dict(o.split("=", 1) for o in row.get("overrides", []) if "=" in o)


def reward_scale_of(row: dict) -> float:
    """The reward-loss scale a row was trained at (`model.reward_scale`, 1 when not overridden)."""
    return float(_override_dict(row).get("model.reward_scale", 1))


def variant_label(variant: str, data: str) -> str:
    """How a variant on a dataset is shown: the variant alone on the random dataset, else with the dataset."""
    return variant if data == "random" else f"{variant} ({data})"


def is_floor(variant: str) -> bool:
    """The objective-free floor a curve is read against: `none` and its variants (`none_r100`, ...)."""
    return variant == "none" or variant.startswith("none_")


def is_control(variant: str) -> bool:
    """The model-free action-history controls (`actions@W`)."""
    return variant.startswith("actions@")


def probe_of(row: dict) -> tuple:
    """Which probe a row measures: variant x task x background x seed x target x update count x dataset. Runs of
    different lengths can hold the same probe (one_per_probe); the results file keys rows by this and the length."""
    return (row["variant"], row["task"], row["background"], row.get("seed"), row["target"], row.get("updates"),
            data_of(row))


def one_per_probe(rows: list[dict], prefer: str) -> list[dict]:
    """One row per probe (variant x task x background x seed x target x update count x dataset), in `rows`' order.

    A run of N updates and a longer run probed on its way at N (`--probe-at`, `run_updates`) can both hold a row
    of the same probe, e.g. from other machines; `prefer` picks: `point` the run that ended at N (the tables of
    one update count), `curve` the longest run (R² against updates: every point of a curve from one run).
    """
    if prefer not in ("point", "curve"):
        raise ValueError(f"prefer must be 'point' or 'curve', got {prefer!r}")
    chosen: dict[tuple, tuple[int, int]] = {}  # probe -> (rank, index of its row)
    for i, r in enumerate(rows):
        key = probe_of(r)
        length = int(r.get("run_updates") or r.get("updates") or 0)
        rank = -length if prefer == "point" else length
        if key not in chosen or rank >= chosen[key][0]:  # a tie: the later row, as the results file keeps it
            chosen[key] = (rank, i)
    keep = {i for _, i in chosen.values()}
    return [r for i, r in enumerate(rows) if i in keep]


def summarize(rows: list[dict]) -> list[dict]:
    """Mean, min and max of r2_mean over seeds, per variant x task x background x target x dataset (`data`);
    each entry also has `label`, the variant as tables show it. A probe held by a point run and a curve's run
    counts once, the point run's (`one_per_probe`)."""
    groups: dict[tuple, list[float]] = {}
    for r in one_per_probe(rows, "point"):
        if r["r2_mean"] is not None:
            groups.setdefault((r["variant"], r["task"], r["background"], r["target"], data_of(r)),
                              []).append(r["r2_mean"])
    return [{"variant": v, "task": t, "background": b, "target": g, "data": d, "label": variant_label(v, d),
             "mean": float(np.mean(x)), "min": float(np.min(x)), "max": float(np.max(x)), "seeds": len(x)}
            for (v, t, b, g, d), x in sorted(groups.items())]


def best_controls(rows: list[dict], target: str = "state") -> dict[tuple[str, str, str], tuple[str, float]]:
    """Per (task, background, data): the action-history control with the highest `target` R² -> (variant, R²)."""
    best: dict[tuple[str, str, str], tuple[str, float]] = {}
    for s in summarize([r for r in rows if is_control(r["variant"]) and r["target"] == target]):
        key = (s["task"], s["background"], s["data"])
        if key not in best or s["mean"] > best[key][1]:
            best[key] = (s["variant"], s["mean"])
    return best


def table(rows: list[dict], against_controls: bool = False) -> str:
    """Markdown table: per variant x task, state R² (posterior, prior k=15) clean / natural, the natural state
    R² on other episodes of the training videos (state_seen), reward R², and leakage.

    against_controls: two more columns, the state R² clean / natural minus that of the best action-history
    control (`actions@W`) on the same task, background and dataset: what the pixels added to the actions alone
    (mean over seeds, min–max).
    """
    summary = {(s["label"], s["task"], s["background"], s["target"]): s for s in summarize(rows)}
    variants = list(dict.fromkeys(variant_label(r["variant"], data_of(r)) for r in rows))
    data = {variant_label(r["variant"], data_of(r)): data_of(r) for r in rows}
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    natural = [b for b in dict.fromkeys(r["background"] for r in rows) if b != "none"]
    controls = best_controls(rows) if against_controls else {}

    def cell(v, t, b, g):
        s = summary.get((v, t, b, g))
        return "–" if s is None else f"{s['mean']:.2f} ({s['min']:.2f}–{s['max']:.2f})"

    def over_control(v, t, b):
        s, best = summary.get((v, t, b, "state")), controls.get((t, b, data[v]))
        if s is None or best is None or is_control(s["variant"]):
            return "–"
        return f"{s['mean'] - best[1]:+.2f} ({s['min'] - best[1]:+.2f}–{s['max'] - best[1]:+.2f})"

    def diverged(v, t, b):
        # A run whose world-model loss overflowed or blew up (its probes then read a broken latent).
        runs = {(r["seed"], r["final_loss"]) for r in rows
                if (variant_label(r["variant"], data_of(r)), r["task"], r["background"]) == (v, t, b)}
        return f"{sum(1 for _, loss in runs if not loss < DIVERGED_LOSS)}/{len(runs)}" if runs else "–"

    extra = " | state R² clean − best actions@W | state R² natural − best actions@W" if against_controls else ""
    lines = ["| variant | task | state R² clean | state R² natural | state R² natural, training videos "
             "| state@15 R² clean | state@15 R² natural "
             "| reward R² clean | reward R² natural | leakage R² (background) | diverged runs clean, natural"
             + extra + " |", "|" + "---|" * (11 + 2 * against_controls)]
    for t in tasks:
        for v in variants:
            if not any(key[:2] == (v, t) for key in summary):  # a variant run on other tasks only
                continue
            nat = natural[0] if natural else "builtin"
            line = (f"| {v} | {t} | {cell(v, t, 'none', 'state')} | {cell(v, t, nat, 'state')} | "
                    f"{cell(v, t, nat, 'state_seen')} | "
                    f"{cell(v, t, 'none', 'state@15')} | {cell(v, t, nat, 'state@15')} | "
                    f"{cell(v, t, 'none', 'reward')} | {cell(v, t, nat, 'reward')} | "
                    f"{cell(v, t, nat, 'background')} | {diverged(v, t, 'none')}, {diverged(v, t, nat)} |")
            if against_controls:
                line += f" {over_control(v, t, 'none')} | {over_control(v, t, nat)} |"
            lines.append(line)
    return "\n".join(lines)


def coverage(rows: list[dict]) -> str:
    """Per task x background: the test targets' per-dim std (mean over dims), so a reader sees the spread."""
    seen = {}
    for r in rows:
        if r["target"] in ("state", "reward"):
            background = variant_label(r["background"], data_of(r))  # a policy dataset is its own row
            seen[(r["task"], background, r["target"])] = (np.mean(r["target_std"]), np.min(r["target_std"]),
                                                          r["n_train"], r["n_test"])
    lines = ["| task | background | target | test std (mean over dims) | smallest dim std | train / test frames |",
             "|---|---|---|---|---|---|"]
    for (t, b, g), (mean, low, n_train, n_test) in sorted(seen.items()):
        lines.append(f"| {t} | {b} | {g} | {mean:.3f} | {low:.3f} | {n_train} / {n_test} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    """State R² (posterior, prior k=15) clean vs natural per variant, and background leakage beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = {(s["label"], s["task"], s["background"], s["target"]): s for s in summarize(rows)}
    # The model-free controls are reference lines on the state panels, not bars.
    labels = list(dict.fromkeys(variant_label(r["variant"], data_of(r)) for r in rows))
    controls = [v for v in labels if is_control(v)]
    variants = [v for v in labels if v not in controls]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    backgrounds = sorted(dict.fromkeys(r["background"] for r in rows), key=lambda b: b != "none")  # clean first
    panels = [("state", "state R² (posterior)"), ("state@15", "state R² (prior, 15 steps open-loop)"),
              ("background", "background leakage R²")]
    fig, axes = plt.subplots(len(tasks), 3, figsize=(13, 3.2 * len(tasks)), squeeze=False)
    x = np.arange(len(variants))
    for i, task in enumerate(tasks):
        for j, (target, title) in enumerate(panels):
            ax = axes[i, j]
            shown = [b for b in backgrounds if target != "background" or b != "none"]
            width = 0.8 / max(1, len(shown))
            for k, b in enumerate(shown):
                stats = [summary.get((v, task, b, target)) for v in variants]
                mean = [s["mean"] if s else np.nan for s in stats]
                err = np.array([[s["mean"] - s["min"], s["max"] - s["mean"]] if s else [0, 0] for s in stats]).T
                label = "clean" if b == "none" else f"natural ({b})"
                ax.bar(x + (k - (len(shown) - 1) / 2) * width, mean, width, yerr=err, capsize=3, label=label,
                       color="tab:blue" if b == "none" else "tab:orange")
            if target.startswith("state"):
                for style, control in zip(CONTROL_STYLES, controls):
                    level = summary.get((control, task, "none", "state"))
                    if level:
                        ax.axhline(level["mean"], color="tab:gray", ls=style, lw=1.2,
                                   label=f"{control}: last {control.split('@')[1].split(' ')[0]} actions, no model")
            ax.set_xticks(x, variants, rotation=40, ha="right", fontsize=8)
            ax.axhline(0, color="k", lw=0.5)
            low = min([s["min"] for (v, t, b, g), s in summary.items() if t == task and g == target] + [0])
            ax.set_ylim(min(-0.2, low - 0.05), 1.0)
            ax.set_title(f"{task}: {title}", fontsize=9)
            if i == 0 and j < 2:
                ax.legend(fontsize=7)
    fig.suptitle("Linear probes of the frozen latent state (bars: mean over seeds, whiskers: min-max)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def curves(rows: list[dict], task: str, background: str, target: str = "state"
           ) -> dict[str, dict[str, list[tuple[int, float, float, float]]]]:
    """Per dataset, per variant: [(updates, mean, min, max)] of `target` R² over seeds, by update count, each
    seed's points from its longest run (`one_per_probe`).

    The model-free controls (updates 0) are left out; `controls` has their levels.
    """
    out: dict[str, dict[str, list]] = {}
    groups: dict[tuple[str, str, int], list[float]] = {}
    for r in one_per_probe(rows, "curve"):
        if ((r["task"], r["background"], r["target"]) == (task, background, target) and r["r2_mean"] is not None
                and not is_control(r["variant"]) and r.get("updates")):
            groups.setdefault((data_of(r), r["variant"], int(r["updates"])), []).append(r["r2_mean"])
    for (d, v, n), x in sorted(groups.items(), key=lambda item: item[0][2]):
        out.setdefault(d, {}).setdefault(v, []).append((n, float(np.mean(x)), float(np.min(x)), float(np.max(x))))
    # Variants in the order the rows name them, datasets random first.
    order = list(dict.fromkeys(r["variant"] for r in rows))
    return {d: {v: out[d][v] for v in order if v in out[d]}
            for d in sorted(out, key=lambda d: (d != "random", d))}


def plot_curves(rows: list[dict], path: Path, task: str, background: str) -> dict[str, list[str]]:
    """State R² (posterior) against world-model updates on one task x background, one panel per probe dataset.

    Per variant the mean over seeds with a min–max band; `oracle_*` variants (a state head on the latent) dashed,
    the ceiling; `none` (and `none_*`: no representation objective) black, the floor; each action-history
    control `actions@W` a grey horizontal line. A dataset's variants at another reward scale (`model.reward_scale`)
    get their own panel. Returns the variants drawn per panel: the dataset, `<dataset> x<scale>` past scale 1.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = curves(rows, task, background)
    if not lines:
        raise ValueError(f"no probe rows with an update count for {task} on background {background}")
    levels = {(s["data"], s["variant"]): s["mean"] for s in summarize(rows)
              if is_control(s["variant"]) and (s["task"], s["background"], s["target"]) == (task, background, "state")}
    # One panel per dataset x reward scale: a scale changes what the latent is asked to hold, so its curves are
    # read against the floor of their own scale. The oracles (the ceiling) are drawn in every panel of their dataset.
    scale = {r["variant"]: reward_scale_of(r) for r in rows}
    panels: dict[tuple[str, float], dict[str, list]] = {}
    for d, by_variant in lines.items():
        for s in sorted({scale.get(v, 1.0) for v in by_variant if not v.startswith("oracle")}) or [1.0]:
            shown = [v for v in by_variant if v.startswith("oracle") or scale.get(v, 1.0) == s]
            panels[d, s] = {v: by_variant[v] for v in sorted(shown, key=lambda v: not is_floor(v))}
    columns = min(2, len(panels))
    grid_rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(grid_rows, columns, figsize=(7.5 * columns, 4.5 * grid_rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    # Grey is the action controls' colour, black the floor's: the curves take the rest of the cycle.
    colours = iter([c for c in plt.rcParams["axes.prop_cycle"].by_key()["color"] if c != "#7f7f7f"] * 4)
    colour: dict[str, str] = {}
    drawn: dict[str, list[str]] = {}
    for ax, ((d, reward_scale), by_variant) in zip(axes.flat, panels.items()):
        panel = d if reward_scale == 1 else f"{d} x{reward_scale:g}"
        for v, points in by_variant.items():
            n, mean, low, high = (np.array(column) for column in zip(*points))
            floor, ceiling = is_floor(v), v.startswith("oracle")
            if v not in colour:
                colour[v] = "black" if floor else next(colours)
            other = ceiling and scale.get(v, 1.0) != reward_scale  # an oracle drawn beside another scale
            name = (f"{v} (ceiling, reward × {scale.get(v, 1.0):g})" if other else f"{v} (ceiling)" if ceiling
                    else f"{v} (floor)" if floor else v)
            ax.plot(n, mean, marker="o", ms=3, color=colour[v], ls="--" if ceiling else "-",
                    lw=2.2 if floor else 1.5, label=name)
            ax.fill_between(n, low, high, color=colour[v], alpha=0.15, lw=0)
            drawn.setdefault(panel, []).append(v)
        for style, (control, level) in zip(CONTROL_STYLES, [(k[1], x) for k, x in levels.items() if k[0] == d]):
            ax.axhline(level, color="tab:gray", ls=style, lw=1.2,
                       label=f"{control}: last {control.split('@')[1]} actions, no model")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xscale("log")
        updates = sorted({p[0] for points in by_variant.values() for p in points})
        ax.set_xticks(updates, [str(u) for u in updates])
        ax.minorticks_off()
        low = min([p[2] for points in by_variant.values() for p in points] + [0])
        ax.set_ylim(min(-0.1, low - 0.05), 1.0)
        ax.set_xlabel("world-model updates")
        ax.set_ylabel("state R² (posterior, held-out episodes)")
        run = d.split(":", 1)[-1]
        shown = "random actions held 1-20 steps" if d == "random" else f"run {run}'s actor, on clean frames"
        reward = "" if reward_scale == 1 else f", reward × {reward_scale:g}"
        # Two lines: a policy dataset's run name made one line wider than its panel, running into the next one's.
        ax.set_title(f"{task}, background {background}{reward}:\nepisodes of {shown}", fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("Linear probes of the frozen latent during training (mean over seeds, band: min-max)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return drawn


# ------------------------------------------------------------------------------- the report's ablations
# The report's ch. 5.3 ablations of BTRL on natural cheetah, measured by returns: per key, the value it found
# best (conf/objective/btrl.yaml's default) and what it says. The benchmark's `--ablations` asks the same of
# the latent (the values in benchmarks/bench_repr.py's ABLATIONS).
REPORT_ABLATIONS: dict[str, tuple[float, str]] = {
    "weight": (0.001, "report: best 0.001, collapse above 1"),
    "lambd": (0.01, "report: best 0.01"),
    "proj_dim": (1000, "report: 200 and 1000 differ little"),
}
ABLATION_TITLES = {"weight": "BT loss weight", "lambd": "BT λ (off-diagonal weight)", "proj_dim": "projection size"}


def ablation_value(row: dict, key: str) -> float | None:
    """Where a row sits on ablation `key`'s axis: the value of `objective.<key>` of its `objective=btrl` run (the
    report's optimum when not overridden); None for a row that is not plain BTRL with at most that key changed
    (another objective, another key, or any other override such as a prior target). A reward scale is the
    setting the axis is measured in (`reward_scale_of`), not a change of BTRL."""
    overrides = _ablation_overrides(row)
    if overrides is None:
        return None
    value = overrides.pop(key, None)
    if overrides:
        return None
    return REPORT_ABLATIONS[key][0] if value is None else value


def _ablation_overrides(row: dict) -> dict[str, float] | None:
    """A BTRL row's ablation keys that differ from the report's optima ({} for plain BTRL, an optimum written out
    included); None for a row of another objective or with any other override but the reward scale."""
    overrides = _override_dict(row)
    overrides.pop("model.reward_scale", None)
    if overrides.pop("objective", None) != "btrl":
        return None
    changed: dict[str, float] = {}
    for name, value in overrides.items():
        key = name.removeprefix("objective.")
        if key not in REPORT_ABLATIONS:
            return None
        if float(value) != REPORT_ABLATIONS[key][0]:
            changed[key] = float(value)
    return changed


def is_ablation(row: dict) -> bool:
    """A row of `--ablations`' changed-key variants (`btrl_w0.1`, `btrl_w0.1_r100`, ...): kept out of the other
    tables and figures, which plain `btrl` (at any reward scale) stays in."""
    return bool(_ablation_overrides(row))


# An ablation panel's setting: the task, background, reward scale and probe dataset its points share.
AblationSetting = tuple[str, str, float, str]


def ablation_points(rows: list[dict], updates: int, target: str = "state"
                    ) -> dict[AblationSetting, dict[str, list[tuple[float, float, float, float, int]]]]:
    """Per setting (task, background, reward scale, probe data) with a non-default point, per ablation key:
    [(value, mean, min, max, seeds)] of `target` R² at `updates`, values ascending. A key with only the default
    row is left out."""
    # Per point, per seed: a seed probed twice (two labels of the same run) counts once, its mean.
    groups: dict[tuple[AblationSetting, str, float], dict[int, list[float]]] = {}
    for r in rows:
        if r.get("updates") != updates or r["target"] != target or r.get("r2_mean") is None:
            continue
        setting = (r["task"], r["background"], reward_scale_of(r), data_of(r))
        for key in REPORT_ABLATIONS:
            value = ablation_value(r, key)
            if value is not None:
                groups.setdefault((setting, key, value), {}).setdefault(r["seed"], []).append(r["r2_mean"])
    out: dict[AblationSetting, dict[str, list]] = {}
    for (setting, key, value), by_seed in sorted(groups.items()):
        x = [float(np.mean(v)) for v in by_seed.values()]
        out.setdefault(setting, {}).setdefault(key, []).append(
            (value, float(np.mean(x)), float(np.min(x)), float(np.max(x)), len(x)))
    return {s: {k: p for k, p in keys.items() if len(p) > 1} for s, keys in out.items()
            if any(len(p) > 1 for p in keys.values())}


def ablation_floor(rows: list[dict], setting: AblationSetting, updates: int, target: str = "state"
                   ) -> float | None:
    """Mean R² over seeds of `objective=none` in an ablation's setting (its reward scale and probe data) at
    `updates`, or None: the floor the BTRL points are read against."""
    task, background, scale, data = setting
    x = [r["r2_mean"] for r in rows
         if (r["task"], r["background"], r["target"], r.get("updates"), data_of(r)) ==
         (task, background, target, updates, data) and r.get("r2_mean") is not None
         and reward_scale_of(r) == scale and {k: v for k, v in _override_dict(r).items()
                                              if k != "model.reward_scale"} == {"objective": "none"}]
    return float(np.mean(x)) if x else None


def _setting_title(setting: AblationSetting) -> str:
    task, background, scale, data = setting
    shown = "clean" if background == "none" else f"natural ({background})"
    reward = "" if scale == 1 else f", reward × {scale:g}"
    episodes = "random actions" if data == "random" else f"{data.split(':', 1)[-1]}'s actor"
    return f"{task}, {shown}{reward}\nepisodes of {episodes}"


def _ablation_mean(rows: list[dict], setting: AblationSetting, key: str, value: float, updates: int, target: str
                   ) -> float | None:
    """Mean over seeds of `target` R² at one ablation point (a seed probed under two labels counts once), or None."""
    by_seed: dict[int, list[float]] = {}
    for r in rows:
        if (r.get("updates") == updates and r["target"] == target and r.get("r2_mean") is not None
                and (r["task"], r["background"], reward_scale_of(r), data_of(r)) == setting
                and ablation_value(r, key) == value):
            by_seed.setdefault(r["seed"], []).append(r["r2_mean"])
    return float(np.mean([np.mean(v) for v in by_seed.values()])) if by_seed else None


def ablation_table(rows: list[dict], updates: int) -> str:
    """The ablations' state R² per key x value x setting, with `none`'s in the same setting beside it, the best
    action-history control on the same data (what the actions alone predict), and the background leakage of both."""
    points = ablation_points(rows, updates)
    controls = best_controls(rows)
    lines = ["| ablation | value | task | background | reward scale | probe data | state R² | seeds | `none` "
             "| best actions@W | leakage R² | `none` leakage | report |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def number(x: float | None) -> str:
        return "–" if x is None else f"{x:.2f}"

    for setting, keys in points.items():
        task, background, scale, data = setting
        floor = ablation_floor(rows, setting, updates)
        floor_leakage = ablation_floor(rows, setting, updates, target="background")
        control = controls.get((task, background, data))
        control_cell = "–" if control is None else f"{control[1]:.2f} (`{control[0]}`)"
        for key, values in keys.items():
            best, claim = REPORT_ABLATIONS[key]
            for value, mean, low, high, n in values:
                mark = claim.removeprefix("report: ") if value == best else ""
                leaked = _ablation_mean(rows, setting, key, value, updates, "background")
                lines.append(f"| {key} | {value:g} | {task} | {background} | {scale:g} | {data} "
                             f"| {mean:.2f} ({low:.2f}–{high:.2f}) | {n} | {number(floor)} | {control_cell} "
                             f"| {number(leaked)} | {number(floor_leakage)} | {mark} |")
    return "\n".join(lines)


def plot_ablations(rows: list[dict], path: Path, updates: int) -> None:
    """State R² at `updates` against each ablation key's value (a row of panels per task x background x reward
    scale x probe dataset): mean over seeds with min–max whiskers, `none` in the same setting as the floor, the
    background leakage of both (orange), the best action control as a grey line, the report's best value as a
    vertical line labelled with what the report found by returns; one legend below the panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = ablation_points(rows, updates)
    leakage = ablation_points(rows, updates, target="background")
    if not points:
        raise ValueError(f"no ablation rows (objective=btrl with one of {', '.join(REPORT_ABLATIONS)} changed) at "
                         f"{updates} updates")
    keys = list(REPORT_ABLATIONS)
    fig, axes = plt.subplots(len(points), len(keys), figsize=(4.3 * len(keys), 3.4 * len(points)), squeeze=False)
    controls = best_controls(rows)
    for i, (setting, by_key) in enumerate(points.items()):
        task, background, _, data = setting
        floor = ablation_floor(rows, setting, updates)
        for j, key in enumerate(keys):
            ax = axes[i, j]
            best, claim = REPORT_ABLATIONS[key]
            if key in by_key:
                value, mean, low, high, _ = (np.array(c) for c in zip(*by_key[key]))
                ax.errorbar(value, mean, yerr=[mean - low, high - mean], marker="o", capsize=3, color="tab:blue",
                            label="btrl")
                ax.set_xscale("log")
                ax.set_xticks(value, [f"{v:g}" for v in value])
                ax.minorticks_off()
            else:
                ax.text(0.5, 0.5, "not measured", ha="center", va="center", transform=ax.transAxes, color="gray")
            if floor is not None:
                ax.axhline(floor, color="black", ls="--", lw=1.2, label="none (floor)")
            # Leakage beside the state: does a value that reads less of the agent keep more of the footage?
            leaked = leakage.get(setting, {}).get(key)
            if leaked:
                ax.plot([v for v, *_ in leaked], [m for _, m, *_ in leaked], marker="s", ms=4, ls=":",
                        color="tab:orange", label="btrl leakage (background R²)")
            floor_leakage = ablation_floor(rows, setting, updates, target="background")
            if floor_leakage is not None:
                ax.axhline(floor_leakage, color="tab:orange", ls="--", lw=0.8, label="none leakage")
            control = controls.get((task, background, data))
            if control:
                ax.axhline(control[1], color="tab:gray", ls=":", lw=1.2, label=f"{control[0]} (no model)")
            ax.axvline(best, color="tab:red", lw=1, alpha=0.6)
            ax.text(best, 0.97, f" {claim}", transform=ax.get_xaxis_transform(), fontsize=7, color="tab:red",
                    va="top", ha="left" if best <= min([v for v, *_ in by_key.get(key, [])] or [best]) else "right")
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylim(-0.2, 1.0)
            ax.set_xlabel(ABLATION_TITLES[key])
            ax.set_ylabel("R² (posterior)")
            ax.set_title(_setting_title(setting), fontsize=8)
    # One legend for every panel, below them, so that no panel's points hide behind it.
    entries: dict[str, object] = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    fig.legend(list(entries.values()), list(entries), loc="lower center", ncol=min(len(entries), 6), fontsize=7)
    fig.suptitle(f"The report's BTRL ablations read on the latent at {updates} updates "
                 "(mean over seeds, whiskers: min–max)", fontsize=9)
    fig.tight_layout(rect=(0, 0.35 / (3.4 * len(points)), 1, 1))  # room for the legend
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
