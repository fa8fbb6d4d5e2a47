"""Does it learn? Objectives × behaviours × seeds × backgrounds at `experiment=cpu` on cartpole_swingup.

`make learn-check` (run by hand, not a test; 25-35 min per run on one core). Every combination trains through
the real CLI into <out>/<objective>_<behavior>_<background>_s<seed>; with --parallel up to --jobs runs (default:
one per core) train at once, each logging to <run>.log, with --threads torch threads each (default: the caller's
OMP_NUM_THREADS, else cores / --jobs; two checks side by side each need --threads 1). A random policy is scored once per
task and background on the runs' eval env (>= --random-episodes episodes) and cached with its episode count
and 95% interval in benchmarks/random_baseline.json. Prints, per objective, behaviour and background: the
per-seed finals (mean of the last 2 evaluations), their mean, IQM and 95% bootstrap intervals over seeds, each
against random (goal: every seed >= 3x random), and the share of evaluations on the 70-77 plateau of a constant
saturated action. Writes <out>/learn_check.png (curves), <out>/learn_check_finals.png (finals per seed) and
<out>/learn_check.json. Exit status 1 if any seed misses the goal.

  python benchmarks/learn_check.py                                          # btrl and dreamer, seed 0, natural
  python benchmarks/learn_check.py --objectives dreamer --behaviors dreamer_v1 dreamer_v3 \\
      --seeds 0 1 2 --background none --parallel --out runs/lc_v3_clean      # 6 runs, one per core
  python benchmarks/learn_check.py --random-only --random-episodes 100      # score and cache the baseline only
  python benchmarks/learn_check.py --no-train --out runs/lc_v3_clean ...    # score and plot existing runs
  python benchmarks/learn_check.py --experiment smoke --steps 400           # seconds: does the script work
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig

ROOT = Path(__file__).resolve().parents[1]
TASK, GOAL, LAST_EVALS = "cartpole_swingup", 3.0, 2
# The return of a constant, saturated action on cartpole_swingup: where a stuck actor's evaluations land.
PLATEAU = (70.0, 77.0)
EVAL_TAG = "eval/return"  # what the runs' Evaluate callback logs with their own evaluation policy
UPRIGHT_BIN = 10_000  # env steps per bin of the replay's upright share
RANDOM_CACHE = ROOT / "benchmarks" / "random_baseline.json"
RANDOM_SEED = 0


@dataclass(frozen=True)
class Run:
    """One training run of the check."""

    objective: str
    behavior: str
    background: str
    seed: int
    out: Path

    @property
    def name(self) -> str:
        return f"{self.objective}_{self.behavior}_{self.background}_s{self.seed}"

    @property
    def dir(self) -> Path:
        return self.out / self.name

    @property
    def group(self) -> tuple[str, str, str]:
        return self.objective, self.behavior, self.background

    def command(self, args: argparse.Namespace) -> list[str]:
        command = [sys.executable, "-m", "btrl.train", f"experiment={args.experiment}",
                   f"objective={self.objective}", f"behavior={self.behavior}", f"task={TASK}",
                   f"background={self.background}", f"seed={self.seed}", f"hydra.run.dir={self.dir}"]
        return command + ([f"trainer.steps={args.steps}"] if args.steps else []) + list(args.extra)


def plan(args: argparse.Namespace, out: Path) -> list[Run]:
    """Every objective × behaviour × background × seed."""
    return [Run(o, b, bg, s, out) for o, b, bg, s in
            itertools.product(args.objectives, args.behaviors, args.background, args.seeds)]


# ------------------------------------------------------------------------------------------- training
def run_env(args: argparse.Namespace, environ: Mapping[str, str], jobs: int) -> dict[str, str]:
    """The environment of each run: this checkout's `src` first on PYTHONPATH, MUJOCO_GL, and with --parallel
    the torch threads per run.

    PYTHONPATH: every run then trains the code of the checkout the check was started from, even where the
    virtual environment's editable install points at another (a second worktree sharing one .venv), and a run
    that starts late in the queue does not pick up edits made elsewhere meanwhile.
    """
    env = dict(environ, MUJOCO_GL=environ.get("MUJOCO_GL", "egl"))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "src"), environ.get("PYTHONPATH")) if p)
    if args.parallel:
        env["OMP_NUM_THREADS"] = str(run_threads(args, environ, jobs))
    return env


def train(runs: list[Run], args: argparse.Namespace) -> dict[Path, float]:
    """Fresh runs through `python -m btrl.train` (old run directories are removed); seconds per run.

    One after another with every core, or with --parallel up to `args.jobs` at once, `run_threads` threads each.
    """
    jobs = max(1, min(args.jobs, len(runs))) if args.parallel else 1
    env = run_env(args, os.environ, jobs)
    if args.parallel:
        print(f"{len(runs)} run(s), up to {jobs} at once, {env['OMP_NUM_THREADS']} torch thread(s) each", flush=True)
    queue, running, seconds = list(runs), {}, {}
    while queue or running:
        while queue and len(running) < jobs:
            run = queue.pop(0)
            if run.dir.exists():
                shutil.rmtree(run.dir)  # a leftover replay or checkpoint would turn this into a resume
            command = run.command(args)
            print("$", " ".join(command), flush=True)
            log = open(run.out / f"{run.name}.log", "w") if args.parallel else None  # noqa: SIM115
            proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT if log else None)
            running[run] = (proc, time.perf_counter(), log)
        time.sleep(1.0 if args.parallel else 0.0)
        for run, (proc, start, log) in list(running.items()):
            if (code := proc.wait() if not args.parallel else proc.poll()) is None:
                continue
            del running[run]
            if log:
                log.close()
            if code != 0:
                for other, _, _ in running.values():
                    other.terminate()
                where = f"; see {run.out / (run.name + '.log')}" if log else ""
                raise SystemExit(f"learn_check: the {run.name} run failed (exit {code}){where}")
            seconds[run.dir] = time.perf_counter() - start
            print(f"done: {run.name} in {seconds[run.dir] / 60:.1f} min", flush=True)
    return seconds


def run_threads(args: argparse.Namespace, environ: dict[str, str], jobs: int) -> int:
    """Torch threads per run when `jobs` runs train at once: --threads, else the caller's OMP_NUM_THREADS, else
    cores / jobs.

    The caller's setting wins over the default: two checks side by side, each with one run, used to give each
    run both cores (OMP_NUM_THREADS=2), and four OpenMP threads on two cores made updates 5-7x and collection
    3-4x slower than one run alone.
    """
    if args.threads is not None:
        return args.threads
    if environ.get("OMP_NUM_THREADS", "").isdigit() and int(environ["OMP_NUM_THREADS"]) > 0:
        return int(environ["OMP_NUM_THREADS"])
    return max(1, (os.cpu_count() or 1) // jobs)


def run_seconds(run_dir: Path) -> float:
    """Seconds the run's metrics file spans (for runs trained earlier)."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return float(json.loads(lines[-1])["time"]) if lines else 0.0


# ------------------------------------------------------------------------------------ random baseline
def eval_config(experiment: str, background: str, extra: list[str], objective: str | None = None,
                behavior: str | None = None) -> DictConfig:
    """The config a run of the check would have (its eval env is what the random policy is scored on).

    objective / behavior: the groups of one of the runs, so that an --extra override of a key only that
    group has (e.g. behavior.actor_grad of dreamer_v3) composes here as it does for the run.
    """
    from hydra import compose, initialize_config_dir

    import btrl.train  # noqa: F401  (registers the resolvers the config uses)
    from btrl.config_checks import CONF_DIR

    groups = {"objective": objective, "behavior": behavior}
    overrides = [f"experiment={experiment}", f"task={TASK}", f"background={background}",
                 *(f"{group}={name}" for group, name in groups.items() if name is not None), *extra]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3", job_name="learn_check"):
        return compose(config_name="config", overrides=overrides)


def random_returns(cfg: DictConfig, episodes: int, seed: int = RANDOM_SEED) -> list[float]:
    """Returns of uniform random actions on the eval env of `cfg` (the trainer's eval env seed offset)."""
    from btrl.envs import make_env

    env = make_env(task=cfg.task.name, background=cfg.background.source, split="eval", seed=seed + 10_000,
                   mask=cfg.background.mask, grayscale=cfg.background.grayscale, **cfg.env)
    env.action_space.seed(seed)
    returns = []
    try:
        for _ in range(episodes):
            env.reset()
            total, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return returns


def baseline_key(cfg: DictConfig) -> str:
    """What the random policy's return depends on: task, background (source, mask) and the env's settings."""
    return (f"{cfg.task.name}|{cfg.background.source}|{cfg.background.mask}|gray={cfg.background.grayscale}"
            f"|repeat={cfg.env.action_repeat}|length={cfg.env.episode_length}|size={cfg.env.size}")


def random_baseline(cfg: DictConfig, episodes: int, cache: Path = RANDOM_CACHE, rescore: bool = False) -> dict:
    """The random policy's mean return with its 95% bootstrap interval: cached, scored when missing or short."""
    from btrl.analysis import bootstrap_mean_band

    key = baseline_key(cfg)
    table = json.loads(cache.read_text()) if cache.exists() else {}
    entry = table.get(key)
    if entry and entry["episodes"] >= episodes and not rescore:
        return entry
    start = time.perf_counter()
    returns = random_returns(cfg, episodes)
    mean, low, high, _ = bootstrap_mean_band(np.asarray(returns), seed=RANDOM_SEED)
    entry = {"episodes": len(returns), "mean": float(mean[0]), "std": float(np.std(returns)),
             "ci95": [float(low[0]), float(high[0])], "seed": RANDOM_SEED,
             "seconds": round(time.perf_counter() - start, 1), "returns": [round(r, 3) for r in returns]}
    table = json.loads(cache.read_text()) if cache.exists() else {}  # re-read: another check may have written
    table[key] = entry
    cache.write_text(json.dumps(dict(sorted(table.items())), indent=1) + "\n")
    return entry


# ------------------------------------------------------------------------------------------ statistics
def replay_upright(run_dir: Path, bin_steps: int = UPRIGHT_BIN) -> list[float]:
    """Share of a run's collected steps with the pole within 60° of upright (cos > 0.5), per `bin_steps` env steps.

    What the world model could have learned the upright states' reward from: a run on the plateau has none.
    Empty where the episodes have no `state` (cartpole's observation: cart x, cos, sin, velocities).
    """
    from btrl.restore import run_config

    paths = sorted((run_dir / "episodes").glob("*.npz"))
    if not paths:
        return []
    repeat = int(run_config(run_dir).env.action_repeat)
    upright = []
    for path in paths:
        with np.load(path) as episode:
            if "state" not in episode.files:
                return []
            cos = episode["state"][1:, 1]  # (L-1,): the steps the actions led to
        upright.append(cos > 0.5)
    up = np.concatenate(upright)
    step = np.arange(1, len(up) + 1) * repeat  # env step of each collected step (prefill included)
    bins = (step - 1) // bin_steps
    return [float(up[bins == b].mean()) for b in range(int(bins[-1]) + 1)]


def run_rows(evals: pd.DataFrame, runs: list[Run], random_mean: float) -> pd.DataFrame:
    """One row per run from its eval returns (columns run, step, return): final, plateau share, goal."""
    rows = []
    for run in runs:
        curve = evals[evals["run"] == str(run.dir)].sort_values("step")
        if curve.empty:
            raise SystemExit(f"learn_check: no evaluations in {run.dir}")
        values = curve["return"].to_numpy(float)
        on_plateau = (values >= PLATEAU[0]) & (values <= PLATEAU[1])
        final = float(values[-LAST_EVALS:].mean())
        rows.append({"objective": run.objective, "behavior": run.behavior, "background": run.background,
                     "seed": run.seed, "run_dir": str(run.dir), "env_steps": int(curve["step"].iat[-1]),
                     "evals": values.round(1).tolist(), "final_return": final,
                     "ratio_to_random": final / random_mean if random_mean > 0 else float("nan"),
                     "plateau_share": float(on_plateau.mean()),
                     "last_evals_on_plateau": bool(on_plateau[-LAST_EVALS:].all()),
                     "replay_upright": [round(u, 4) for u in replay_upright(run.dir)]})
    frame = pd.DataFrame(rows)
    frame["passed"] = frame["ratio_to_random"] >= GOAL
    return frame


def group_summary(rows: pd.DataFrame, random_mean: float, n_boot: int = 2000) -> list[dict]:
    """Per objective, behaviour and background: finals per seed, mean, IQM, their 95% bootstrap CIs over seeds."""
    from btrl.analysis import stratified_bootstrap_ci

    groups = []
    for (objective, behavior, background), group in rows.groupby(["objective", "behavior", "background"], sort=False):
        group = group.sort_values("seed")
        finals = group["final_return"].to_numpy(float)
        stats = {}
        for metric in ("mean", "iqm"):
            point, low, high = stratified_bootstrap_ci({TASK: finals}, metric, n_boot=n_boot)
            stats[metric] = {"return": point, "ci95": [low, high],
                             "ratio_to_random": point / random_mean, "ratio_ci95": [low / random_mean,
                                                                                   high / random_mean]}
        groups.append({"objective": objective, "behavior": behavior, "background": background,
                       "seeds": group["seed"].tolist(), "finals": finals.round(2).tolist(), **stats,
                       "seeds_passed": int(group["passed"].sum()),
                       # The per-seed shares (of unrounded returns) weighted by their evaluations, not the rounded
                       # `evals`: 77.04 is off the plateau in both.
                       "plateau_share": float(np.average(group["plateau_share"], weights=group["evals"].map(len))),
                       "seeds_ending_on_plateau": int(group["last_evals_on_plateau"].sum()),
                       "replay_upright": _mean_lists(group["replay_upright"])})
    return groups


def _mean_lists(lists: pd.Series) -> list[float]:
    """Element-wise mean of lists, over the longest prefix that every list has."""
    common = min((len(x) for x in lists), default=0)
    return [round(float(np.mean([x[i] for x in lists])), 4) for i in range(common)]


def print_summary(groups: list[dict], random: dict[str, dict]) -> None:
    print(f"\n{TASK}: final = mean of the last {LAST_EVALS} evaluations; goal: every seed >= {GOAL:g}x random; "
          f"plateau = evaluations in [{PLATEAU[0]:g}, {PLATEAU[1]:g}]")
    for background, entry in random.items():
        print(f"random policy ({background}): {entry['mean']:.1f} (95% CI {entry['ci95'][0]:.1f}-"
              f"{entry['ci95'][1]:.1f}, {entry['episodes']} episodes) -> goal {GOAL * entry['mean']:.1f}")
    header = (f"{'objective':10s} {'behavior':11s} {'background':10s} {'finals per seed':24s} {'mean [95% CI]':22s} "
              f"{'IQM [95% CI]':22s} {'x random (mean)':16s} {'>= goal':7s} {'plateau':8s}")
    print(header)
    for g in groups:
        mean, iqm = g["mean"], g["iqm"]
        finals = ", ".join(f"{f:.1f}" for f in g["finals"])
        print(f"{g['objective']:10s} {g['behavior']:11s} {g['background']:10s} {finals:24s} "
              f"{mean['return']:6.1f} [{mean['ci95'][0]:6.1f}, {mean['ci95'][1]:6.1f}] "
              f"{iqm['return']:6.1f} [{iqm['ci95'][0]:6.1f}, {iqm['ci95'][1]:6.1f}] "
              f"{mean['ratio_to_random']:4.2f} [{mean['ratio_ci95'][0]:.2f}, {mean['ratio_ci95'][1]:.2f}] "
              f"{g['seeds_passed']}/{len(g['seeds']):<5d} {100 * g['plateau_share']:5.0f}%  "
              f"({g['seeds_ending_on_plateau']} seed(s) end on it)")
        if g["replay_upright"]:
            print(f"{'':33s} replay within 60° of upright, per {UPRIGHT_BIN // 1000}k env steps (mean over seeds): "
                  + " ".join(f"{u:.2f}" for u in g["replay_upright"]))


# -------------------------------------------------------------------------------------------- figures
def label(run: Run, runs: list[Run]) -> str:
    """Curve label: objective, plus the behaviour when the check compares several."""
    return f"{run.objective} + {run.behavior}" if len({r.behavior for r in runs}) > 1 else run.objective


def plot_curves(runs: list[Run], random: dict[str, dict], path: Path, tag: str = EVAL_TAG) -> None:
    """Mean eval return over seeds with its bootstrap band, one panel per background; random dotted, plateau grey."""
    from btrl.analysis import load_runs, plot_returns

    df = load_runs([r.dir for r in runs])
    df["objective"] = df["run"].map({str(r.dir): label(r, runs) for r in runs})
    fig = plot_returns(df, tag=tag)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    # plot_returns draws one panel per (task, background), sorted; our backgrounds sort the same way.
    for ax, background in zip(axes, sorted(random)):
        ax.axhline(random[background]["mean"], color="black", ls=":", lw=1.2, label="random policy")
        ax.axhspan(*PLATEAU, color="grey", alpha=0.15, lw=0, label="plateau (constant action)")
    handles = {}
    for ax in axes:
        for handle, name in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(name, handle)
    for legend in list(fig.legends):  # redraw the figure's legend with the new lines in it
        legend.remove()
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncols=3, frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")


def plot_finals(groups: list[dict], random: dict[str, dict], path: Path) -> None:
    """Per group: each seed's final (dots), the IQM with its 95% interval (bar), random and the goal (lines)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(max(4.0, 1.4 * len(groups) + 1.5), 3.6), layout="constrained")
    ax = fig.subplots()
    for i, g in enumerate(groups):
        low, high = g["iqm"]["ci95"]
        ax.errorbar(i, g["iqm"]["return"], yerr=[[g["iqm"]["return"] - low], [high - g["iqm"]["return"]]],
                    fmt="s", color="C0", capsize=4, label="IQM, 95% CI" if i == 0 else None)
        jitter = np.linspace(-0.12, 0.12, len(g["finals"])) if len(g["finals"]) > 1 else [0.0]
        ax.scatter(i + np.asarray(jitter), g["finals"], color="C1", s=18, zorder=3,
                   label="seeds" if i == 0 else None)
    for n, (background, entry) in enumerate(random.items()):
        ax.axhline(entry["mean"], color="black", ls=":", lw=1, label=f"random ({background})" if n < 2 else None)
        ax.axhline(GOAL * entry["mean"], color="black", ls="--", lw=1, label=f"{GOAL:g}x random" if n == 0 else None)
    ax.axhspan(*PLATEAU, color="grey", alpha=0.15, lw=0, label="plateau")
    ax.set_xticks(range(len(groups)), [f"{g['objective']}\n{g['behavior']}\n{g['background']}" for g in groups],
                  fontsize=8)
    ax.set_ylabel(f"final eval return ({TASK})")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")


# ---------------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[2:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--objectives", nargs="+", default=["btrl", "dreamer"])
    parser.add_argument("--behaviors", nargs="+", default=["dreamer_v1"], help="behavior= options (dreamer_v1, "
                        "dreamer_v3)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--background", nargs="+", default=["builtin"], choices=["builtin", "none"],
                        help="builtin: natural videos; none: clean DMC (tells the agent's faults from the videos')")
    parser.add_argument("--steps", type=int, default=None, help="trainer.steps (default: the experiment's)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "learn_check")
    parser.add_argument("--experiment", default="cpu", help="experiment config (smoke: a quick dry run)")
    parser.add_argument("--parallel", action="store_true", help="train up to --jobs runs at once, one core each")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="runs at once with --parallel "
                        "(default: the number of cores)")
    parser.add_argument("--threads", type=int, default=None, choices=range(1, 1025), metavar="N",
                        help="torch threads per run with --parallel (default: OMP_NUM_THREADS if set, else cores / "
                        "--jobs)")
    parser.add_argument("--random-episodes", type=int, default=100,
                        help="random-policy episodes per background (cached; rescored only if the cache has fewer)")
    parser.add_argument("--random-cache", type=Path, default=RANDOM_CACHE)
    parser.add_argument("--rescore-random", action="store_true", help="score the random policy again")
    parser.add_argument("--random-only", action="store_true", help="only score (and cache) the random baseline")
    parser.add_argument("--no-train", action="store_true", help="only score and plot existing runs in --out")
    parser.add_argument("--eval-tag", default=EVAL_TAG, metavar="TAG",
                        help=f"the evaluations to score (default {EVAL_TAG}; e.g. eval/return_mean_policy for "
                             "callbacks.evaluate.extra_policies=[mean]); other tags write learn_check_<name>.*")
    parser.add_argument("--extra", nargs="*", default=[], metavar="OVERRIDE", help="more btrl-train overrides")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    random = {}
    for background in args.background:
        cfg = eval_config(args.experiment, background, args.extra, args.objectives[0], args.behaviors[0])
        random[background] = random_baseline(cfg, args.random_episodes, args.random_cache, args.rescore_random)
        entry = random[background]
        print(f"random policy ({background}, {baseline_key(cfg)}): {entry['mean']:.1f} ± {entry['std']:.1f}, "
              f"95% CI {entry['ci95'][0]:.1f}-{entry['ci95'][1]:.1f} over {entry['episodes']} episodes", flush=True)
    if args.random_only:
        return 0

    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    runs = plan(args, out)
    if args.no_train:
        missing = [str(r.dir) for r in runs if not (r.dir / "metrics.jsonl").exists()]
        if missing:
            raise SystemExit(f"learn_check --no-train: no runs at {', '.join(missing)}")
        seconds = {r.dir: run_seconds(r.dir) for r in runs}
    else:
        seconds = train(runs, args)

    from btrl.analysis import eval_returns, load_runs

    evals = eval_returns(load_runs([r.dir for r in runs]), tag=args.eval_tag).dropna(subset=["return"])
    rows = pd.concat([run_rows(evals, [r for r in runs if r.background == bg], random[bg]["mean"])
                      for bg in args.background], ignore_index=True)
    rows["train_seconds"] = rows["run_dir"].map({str(d): round(s, 1) for d, s in seconds.items()})
    groups = [g for bg in args.background
              for g in group_summary(rows[rows["background"] == bg], random[bg]["mean"])]
    print_summary(groups, random)
    # Scored by another tag (e.g. a dreamer_v3 run's mean policy beside its sampled one): files of their own.
    stem = "learn_check" if args.eval_tag == EVAL_TAG else f"learn_check_{args.eval_tag.split('/')[-1]}"
    plot_curves(runs, random, out / f"{stem}.png", tag=args.eval_tag)
    plot_finals(groups, random, out / f"{stem}_finals.png")
    summary = {"task": TASK, "goal_ratio": GOAL, "last_evals": LAST_EVALS, "plateau": PLATEAU,
               "experiment": args.experiment, "steps": args.steps, "extra": args.extra, "eval_tag": args.eval_tag,
               "random": {bg: {k: v for k, v in e.items() if k != "returns"} for bg, e in random.items()},
               "groups": groups, "runs": rows.to_dict(orient="records")}
    (out / f"{stem}.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out / f'{stem}.png'}, {out / f'{stem}_finals.png'} and {out / f'{stem}.json'}")
    return 0 if bool(rows["passed"].all()) else 1


if __name__ == "__main__":
    sys.exit(main())
