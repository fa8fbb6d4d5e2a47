"""The README's two generated tables: which preset to run (with what it scored here) and the results at a glance.

The words (what a user wants, the command, the caveat) are written here once; every number comes from results/.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from btrl.analysis import learncheck, representation


@dataclass(frozen=True)
class Pick:
    """One line of the "Which preset" table: a learn-check group that stands for it, or none."""

    want: str
    command: str
    caveat: str
    row: str | None = None
    objective: str | None = None
    behavior: str | None = None
    policy: str | None = None


PICKS = (
    Pick("see it run, in seconds", "btrl-train experiment=smoke", "the tests' size: it trains nothing useful"),
    Pick("a CPU run that learns", "btrl-train experiment=cpu_best background=none task=cartpole_swingup",
         "clean frames; about 75–110 min a run on one core", "v3_best_clean", "dreamer", "dreamer_v3", "sample"),
    Pick("the report's agent (Dreamer v1) on a CPU", "btrl-train experiment=cpu objective=dreamer background=none "
         "task=cartpole_swingup", "most seeds stall on the 70–77 plateau", "v3_clean", "dreamer", "dreamer_v1",
         "mean"),
    Pick("a decoder-free objective on a CPU", "btrl-train experiment=cpu objective=btrl_r2 background=none "
         "task=cartpole_swingup", "two seeds; the report's BTRL form stays on the plateau", "btrl_r2_v1_clean",
         "btrl_r2", "dreamer_v1", "mean"),
    Pick("natural backgrounds on a CPU", "btrl-train experiment=cpu objective=none model.reward_scale=100 "
         "task=cartpole_swingup", "no objective meets the goal on natural cartpole at this budget",
         "none_r100_natural", "none", "dreamer_v1", "mean"),
    Pick("the report's comparison (GPU)", "btrl-train -m experiment=paper_main",
         "54 runs of 500k env steps at Dreamer v1's sizes; not run here (no GPU)"),
)


def _short_cpu(meta: dict) -> str:
    return f"{'EPYC' if 'EPYC' in meta['cpu'] else 'Xeon'}, {meta['precision']}"


def group_score(res, row: str, objective: str, behavior: str, policy: str) -> tuple[dict, dict, list[dict]]:
    """The learn-check summary of one group of a row, the row's settings, and its fresh-episode replays."""
    data = res["learn_check"]
    runs = [r for r in data["runs"] if r["row"] == row and r["objective"] == objective
            and r["behavior"] == behavior and r["policy"] == policy]
    if not runs:
        raise ValueError(f"no learn-check runs of {objective} + {behavior} ({policy}) in row {row!r}")
    summary = learncheck.summarize(runs, res.random_mean(runs[0]["background"]))
    # Replays of these runs' checkpoints on fresh episodes (an eval seed other than the training-time one).
    name = f"{objective}_{behavior}_{runs[0]['background']}_s"
    fresh = [r for r in res["checkpoint_evals"]["rows"] if r["row"] == row and r["policy"] == policy
             and Path(r["run"]).name.startswith(name) and r["eval_seed"] != r["seed"] + 10_000]
    return summary, data["rows"][row], fresh


def score_text(res, pick: Pick) -> str:
    """"k / n seeds ≥ goal, mean [95% CI]" of a pick's group, with the CPU, and its fresh-episode replays."""
    summary, meta, fresh = group_score(res, pick.row, pick.objective, pick.behavior, pick.policy)
    low, high = summary["mean"]["ci95"]
    text = (f"{summary['seeds_passed']} / {len(summary['seeds'])} seeds ≥ goal, {summary['mean']['return']:.1f} "
            f"[{low:.1f}, {high:.1f}] ({_short_cpu(meta)})")
    if fresh:
        goal = learncheck.GOAL * res.random_mean("none")
        passed = sum(sum(r["returns"]) / len(r["returns"]) >= goal for r in fresh)
        text += f"; {passed} / {len(fresh)} on {fresh[0]['episodes']} fresh episodes"
    return text


def table_presets(res) -> str:
    """What you want → the command → what it scored here (learn check, clean or natural cartpole) → the caveat."""
    lines = ["| you want | run | scored here (cartpole, final of 2 evaluations × 2 episodes) | caveat |",
             "|---|---|---|---|"]
    for pick in PICKS:
        score = score_text(res, pick) if pick.row else "–"
        lines.append(f"| {pick.want} | `{pick.command}` | {score} | {pick.caveat} |")
    return "\n".join(lines)


def _state_r2(res, variant: str, updates: int, background: str = "builtin") -> dict:
    rows = [r for r in res["representation"]["rows"] if r["variant"] == variant and r.get("updates") == updates
            and r["task"] == "cartpole_swingup" and r["background"] == background and r["target"] == "state"
            and representation.data_of(r) == "random"]
    (summary,) = representation.summarize(rows)
    return summary


def table_headline(res) -> str:
    """The headline numbers, each with the page that explains it."""
    def lc(row: str, objective: str, behavior: str, policy: str) -> str:
        s, meta, _ = group_score(res, row, objective, behavior, policy)
        return f"{s['seeds_passed']} / {len(s['seeds'])} seeds, mean {s['mean']['return']:.1f}"

    def r2(variant: str, updates: int) -> str:
        s = _state_r2(res, variant, updates)
        return f"{s['mean']:.2f} ({s['min']:.2f}–{s['max']:.2f}, {s['seeds']} seeds)"

    # The Xeon's rows: a bench on another machine adds rows of the same names beside them.
    speed = {r["name"]: r for r in res["speed"]["rows"] if r.get("machine") == "AMX Xeon"}
    goal = learncheck.GOAL * res.random_mean("none")
    rows = [
        ("Does it learn clean cartpole on a CPU (≥ " + f"{goal:.1f}, 3× random)?",
         f"`cpu_best`: {lc('v3_best_clean', 'dreamer', 'dreamer_v3', 'sample')}", "learning_dreamer_v3.md"),
        ("… with DreamerV3's world model (`cpu_dreamer_v3`)?",
         f"{lc('v3_model_clean', 'dreamer', 'dreamer_v3', 'sample')}", "world_model_v3.md"),
        ("… with the report's Dreamer v1 behaviour?",
         f"Dreamer {lc('v3_clean', 'dreamer', 'dreamer_v1', 'mean')}; `btrl_r2` "
         f"{lc('btrl_r2_v1_clean', 'btrl_r2', 'dreamer_v1', 'mean')}", "learning.md"),
        ("… on natural cartpole?",
         f"`none` × 100 reward {lc('none_r100_natural', 'none', 'dreamer_v1', 'mean')}; `btrl_r2` × 100 "
         f"{lc('btrl_r2_r100_natural', 'btrl_r2', 'dreamer_v1', 'mean')}; Dreamer "
         f"{lc('natural_v1', 'dreamer', 'dreamer_v1', 'mean')}; under `cpu_best`, × 100: `btrl` "
         f"{lc('btrl_vs_none_r100_natural', 'btrl', 'dreamer_v3', 'sample')}, `none` "
         f"{lc('btrl_vs_none_r100_natural', 'none', 'dreamer_v3', 'sample')}", "learning_natural.md"),
        ("Does a latent read natural cartpole's state (probe R², 2000 updates)?",
         f"best unsupervised `none_r100` {r2('none_r100', 2000)}; state-supervised ceiling "
         f"{r2('oracle_w10', 2000)}; the last 50 actions alone, no pixels, "
         f"{_state_r2(res, 'actions@50', 0)['mean']:.2f}",
         "representations.md"),
        ("How fast is an update (Dreamer v1 sizes, 50 × 50, AMX Xeon, bf16)?",
         f"BTRL {speed['update/btrl/bf16']['ratio']:.2f}×, Dreamer {speed['update/dreamer/bf16']['ratio']:.2f}× "
         "the plain PyTorch update", "benchmarks.md"),
    ]
    lines = ["| question | answer | explained in |", "|---|---|---|"]
    lines += [f"| {q} | {a} | [docs/{page}](docs/{page}) |" for q, a, page in rows]
    return "\n".join(lines)


def table_old_discount(res) -> str:
    """The learn-check rows whose Dreamer v1 runs trained in bf16, where the discount γ = 0.99 was rounded to
    bf16's 0.98828125 (fixed since: returns, discounts and weights are float32 under any autocast)."""
    data = res["learn_check"]
    lines = ["| row | setting | runs with `dreamer_v1` in bf16 |", "|---|---|---|"]
    for name, meta in data["rows"].items():
        runs = [r for r in data["runs"] if r["row"] == name and r["behavior"] == "dreamer_v1"]
        if runs and meta["precision"] == "bf16":
            lines.append(f"| `{name}` | {meta['label']} | {len(runs)} |")
    return "\n".join(lines)
