"""Does it learn? Objectives × behaviours × seeds × backgrounds at `experiment=cpu` on cartpole_swingup.

`make learn-check` (run by hand, not a test; 25-35 min per run on one core). Every combination trains through
the real CLI into <out>/<objective>_<behavior>_<background>_s<seed>; with --parallel up to --jobs runs (default:
one per core) train at once, each logging to <run>.log, with --threads torch threads each (default: the caller's
OMP_NUM_THREADS, else cores / --jobs; two checks side by side each need --threads 1, and may share --out: a run one
of them trains, the other waits for). A random policy is scored once per
task and background on the runs' eval env (>= --random-episodes episodes) and cached with its episode count
and 95% interval in results/random_baseline.json. Each run's last checkpoint is then replayed on 8 fresh
episodes per evaluation policy (btrl-eval's `evaluate_run`, eval seed 20000; the held-out videos, and with
--fresh-splits eval train the training videos too). Prints, per objective, behaviour,
background and evaluation policy: the per-seed finals (mean of the last 2 evaluations), their mean, IQM and 95%
bootstrap intervals over seeds, each against random (goal: every seed >= 3x random), the share of evaluations on
the 70-77 plateau of a constant saturated action, and each seed's fresh-episode return. Writes, in the results'
schema (results/README.md), <out>/learn_check.json and <out>/checkpoint_evals.json, and <out>/learn_check.png
(curves) and <out>/learn_check_finals.png; with --row NAME it merges them into results/ as that row.
Exit status 1 if any seed misses the goal.

  python benchmarks/learn_check.py                                          # btrl and dreamer, seed 0, natural
  python benchmarks/learn_check.py --objectives dreamer --behaviors dreamer_v1 dreamer_v3 \\
      --seeds 0 1 2 --background none --parallel --out runs/lc_v3_clean      # 6 runs, one per core
  python benchmarks/learn_check.py --random-only --random-episodes 100      # score and cache the baseline only
  python benchmarks/learn_check.py --no-train --out runs/lc_v3_clean ...    # score and plot existing runs
  python benchmarks/learn_check.py --resume --out runs/lc_v3_clean ...      # after a stop: go on where runs were
  python benchmarks/learn_check.py --experiment smoke --steps 400           # seconds: does the script work
  python benchmarks/learn_check.py --reproduce v3_pink_kl_clean --parallel  # a past row of results/learn_check.json
  python benchmarks/learn_check.py --experiment cpu_best --objectives dreamer --behaviors dreamer_v3 \\
      --background none --seeds 5 6 --parallel --row v3_best_clean          # more seeds of a row, merged into results/
"""

from __future__ import annotations

import argparse
import fcntl
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping
from typing import IO
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from btrl.analysis import learncheck  # noqa: E402
from btrl.analysis.learncheck import GOAL, LAST_EVALS, PLATEAU, TASK  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EVAL_TAG = "eval/return"  # what the runs' Evaluate callback logs with their own evaluation policy
UPRIGHT_BIN = 10_000  # env steps per bin of the replay's upright share
RANDOM_CACHE = ROOT / "results" / "random_baseline.json"
FRESH_SEED = 20_000  # eval seed of the fresh episodes; the training-time evaluations use seed + 10000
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

    def command(self, args: argparse.Namespace, resume: bool = False) -> list[str]:
        """The btrl-train command; resume: continue from the run directory's checkpoint."""
        command = [sys.executable, "-m", "btrl.train", f"experiment={args.experiment}",
                   f"objective={self.objective}", f"behavior={self.behavior}", f"task={TASK}",
                   f"background={self.background}", f"seed={self.seed}", f"hydra.run.dir={self.dir}"]
        command += ([f"trainer.steps={args.steps}"] if args.steps else []) + list(args.extra)
        return command + ([f"resume={self.dir}"] if resume else [])


def plan(args: argparse.Namespace, out: Path) -> list[Run]:
    """Every objective × behaviour × background × seed."""
    return [Run(o, b, bg, s, out) for o, b, bg, s in
            itertools.product(args.objectives, args.behaviors, args.background, args.seeds)]


# ------------------------------------------------------------------------------------------- training
def run_status(run_dir: Path) -> str:
    """'finished' (its checkpoint is at the run's own trainer.steps), 'started' (a checkpoint short of them) or
    'new' (no readable checkpoint, or no run at all)."""
    from btrl.callbacks import load_checkpoint
    from btrl.restore import run_config

    checkpoint = load_checkpoint(run_dir) if (run_dir / ".hydra" / "config.yaml").exists() else None
    if checkpoint is None:
        return "new"
    return "finished" if checkpoint["counters"]["env_step"] >= run_config(run_dir).trainer.steps else "started"


def claim(run: Run) -> IO | None:
    """Hold <out>/<run>.lock for as long as this check trains the run; None if another check holds it.

    Two checks may share an out folder (each with its own objectives, one per core). Without the lock, one that
    reaches a run the other is training would resume it too, or remove its directory as 'new' before its first
    checkpoint. The lock is an flock: it goes when its holder's process ends, a killed one included.
    """
    run.out.mkdir(parents=True, exist_ok=True)
    handle = open(run.out / f"{run.name}.lock", "a")  # noqa: SIM115 (held until the run ends)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        return None
    return handle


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
    With --resume a run that has a checkpoint continues from it and a finished one is kept as it is (a
    learn check outlasts a session: 6 runs of `cpu_best` are about 5 h on 2 cores); their seconds are then what
    their metrics span, the earlier part included. A run another check is training (`claim`) waits at the back of
    the queue until that check lets it go, and is then kept, resumed or started by its status then.
    """
    jobs = max(1, min(args.jobs, len(runs))) if args.parallel else 1
    env = run_env(args, os.environ, jobs)
    if args.parallel:
        print(f"{len(runs)} run(s), up to {jobs} at once, {env['OMP_NUM_THREADS']} torch thread(s) each", flush=True)
    queue, running, seconds, waiting = list(runs), {}, {}, set()
    while queue or running:
        for run in list(queue):
            if len(running) >= jobs:
                break
            if (lock := claim(run)) is None:
                if run not in waiting:
                    print(f"waiting: {run.name} trains in another learn check", flush=True)
                    waiting.add(run)
                continue
            queue.remove(run)
            status = run_status(run.dir) if args.resume or run in waiting else "new"
            if status == "finished":
                lock.close()
                print(f"kept: {run.name}, finished before", flush=True)
                seconds[run.dir] = run_seconds(run.dir)
                continue
            if status == "new" and run.dir.exists():
                shutil.rmtree(run.dir)  # a leftover replay or checkpoint would turn this into a resume
            command = run.command(args, resume=status == "started")
            print("$", " ".join(command), flush=True)
            mode = "a" if status == "started" else "w"  # a resumed run's log goes on after its first part
            log = open(run.out / f"{run.name}.log", mode) if args.parallel else None  # noqa: SIM115
            proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT if log else None)
            running[run] = (proc, time.perf_counter(), log, status, lock)
        time.sleep(1.0 if args.parallel or not running else 0.0)  # not running: every queued run is waiting
        for run, (proc, start, log, status, lock) in list(running.items()):
            if (code := proc.wait() if not args.parallel else proc.poll()) is None:
                continue
            del running[run]
            lock.close()
            if log:
                log.close()
            if code != 0:
                for other, *_ in running.values():
                    other.terminate()
                where = f"; see {run.out / (run.name + '.log')}" if log else ""
                raise SystemExit(f"learn_check: the {run.name} run failed (exit {code}){where}")
            seconds[run.dir] = run_seconds(run.dir) if status == "started" else time.perf_counter() - start
            print(f"done: {run.name} in {(time.perf_counter() - start) / 60:.1f} min", flush=True)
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


def experiment_behavior(experiment: str) -> str:
    """The behavior group an experiment config chooses (`dreamer_v3` for cpu_best, `dreamer_v1` for cpu)."""
    from hydra import compose, initialize_config_dir

    import btrl.train  # noqa: F401  (registers the resolvers the config uses)
    from btrl.config_checks import CONF_DIR

    with initialize_config_dir(str(CONF_DIR), version_base="1.3", job_name="learn_check"):
        cfg = compose(config_name="config", overrides=[f"experiment={experiment}"], return_hydra_config=True)
    return str(cfg.hydra.runtime.choices.behavior)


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
    from btrl.analysis import results

    results.save(cache.stem, dict(sorted(table.items())), cache.parent)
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


def result_runs(runs: list[Run], row: str, seconds: dict[Path, float]) -> list[dict]:
    """The runs as rows of results/learn_check.json: one per run and evaluation policy it logged.

    `eval/return` is the run's own evaluation policy (`behavior.eval_policy`, the actor's mean unless `sample`);
    `eval/return_<p>_policy` is an extra one (`callbacks.evaluate.extra_policies`).
    """
    from btrl.analysis import load_runs
    from btrl.restore import run_config

    frame = load_runs([r.dir for r in runs])
    out = []
    for run in runs:
        cfg = run_config(run.dir)
        own = str(cfg.behavior.get("eval_policy", "mean"))
        is_eval = (frame["tag"] == EVAL_TAG) | frame["tag"].str.fullmatch(re.escape(EVAL_TAG) + r"_\w+_policy")
        mine = frame[(frame["run"] == str(run.dir)) & is_eval]
        if mine.empty:
            raise SystemExit(f"learn_check: no evaluations in {run.dir}")
        for tag, curve in mine.groupby("tag", sort=True):
            policy = own if tag == EVAL_TAG else tag.removeprefix(EVAL_TAG + "_").removesuffix("_policy")
            curve = curve.sort_values("step").dropna(subset=["value"])
            out.append({"row": row, "policy": policy, "objective": run.objective, "behavior": run.behavior,
                        "background": run.background, "seed": run.seed, "env_steps": int(curve["step"].iat[-1]),
                        "eval_steps": curve["step"].astype(int).tolist(),
                        "evals": curve["value"].round(2).tolist(),
                        "replay_upright": [round(u, 4) for u in replay_upright(run.dir)],
                        "train_minutes": round(seconds.get(run.dir, 0.0) / 60, 1)})
    return out


def fresh_evaluations(runs: list[Run], result_rows: list[dict], episodes: int, seed: int,
                      splits: tuple[str, ...] = ("eval",)) -> list[dict]:
    """Each run's last checkpoint replayed by btrl-eval on `episodes` fresh episodes (eval seed `seed`, not the
    training-time evaluations'), once per evaluation policy and video split: rows of results/checkpoint_evals.json.

    Four evaluation episodes (the final's two evaluations of two) are too few to carry a claim; these are the
    numbers a seed is judged by in the docs. `splits`: "eval" the held-out videos (the evaluations'), "train" the
    training videos, which tells a policy that fails on new footage from one that fails on any.
    """
    from btrl.evaluate import evaluate_run

    out = []
    for run in runs:
        name = str(run.dir.relative_to(ROOT) if run.dir.is_relative_to(ROOT) else run.dir)
        for policy in sorted({r["policy"] for r in result_rows if r["seed"] == run.seed and r["objective"] ==
                              run.objective and r["behavior"] == run.behavior and r["background"] == run.background}):
            for split in splits:
                result = evaluate_run(run.dir, episodes=episodes, split=split, seed=seed, video=False,
                                      policy=None if run.behavior == "dreamer_v1" else policy)
                out.append({"row": result_rows[0]["row"], "run": name, "seed": run.seed, "policy": policy,
                            "split": split, "env_step": int(result["env_step"]), "eval_seed": seed,
                            "episodes": episodes, "returns": [round(float(x), 2) for x in result["returns"]]})
    return out


def print_summary(rows: list[dict], random: dict[str, dict], fresh: list[dict]) -> None:
    print(f"\n{TASK}: final = mean of the last {LAST_EVALS} evaluations; goal: every seed >= {GOAL:g}x random; "
          f"plateau = evaluations in [{PLATEAU[0]:g}, {PLATEAU[1]:g}]")
    for background, entry in random.items():
        print(f"random policy ({background}): {entry['mean']:.1f} (95% CI {entry['ci95'][0]:.1f}-"
              f"{entry['ci95'][1]:.1f}, {entry['episodes']} episodes) -> goal {GOAL * entry['mean']:.1f}")
    print(f"{'objective':10s} {'behavior':11s} {'background':10s} {'policy':7s} {'finals per seed':30s} "
          f"{'mean [95% CI]':22s} {'IQM [95% CI]':22s} {'x random':9s} {'>= goal':7s} {'plateau':8s}")
    for (objective, behavior, background, policy), group in learncheck.groups_of(rows).items():
        s = learncheck.summarize(group, random[background]["mean"])
        mean, iqm = s["mean"], s["iqm"]
        finals = ", ".join(f"{f:.1f}" for f in s["finals"])
        print(f"{objective:10s} {behavior:11s} {background:10s} {policy:7s} {finals:30s} "
              f"{mean['return']:6.1f} [{mean['ci95'][0]:6.1f}, {mean['ci95'][1]:6.1f}] "
              f"{iqm['return']:6.1f} [{iqm['ci95'][0]:6.1f}, {iqm['ci95'][1]:6.1f}] "
              f"{mean['ratio_to_random']:4.2f}      {s['seeds_passed']}/{len(group):<5d} "
              f"{100 * s['plateau_share']:5.0f}%  ({s['seeds_ending_on_plateau']} seed(s) end on it)")
        goal = GOAL * random[background]["mean"]
        for r in fresh:
            run = next((x for x in group if x["seed"] == r["seed"]), None)
            if run is not None and r["policy"] == policy and Path(r["run"]).name.endswith(
                    f"{objective}_{behavior}_{background}_s{r['seed']}"):
                returns = np.asarray(r["returns"])
                videos = "" if r["split"] == "eval" else " on the training videos"
                print(f"{'':41s} seed {r['seed']}: {r['episodes']} fresh episodes{videos} at {r['env_step'] // 1000}k: "
                      f"{returns.mean():.1f} ± {returns.std():.1f} ({'>=' if returns.mean() >= goal else '<'} goal)")


# ---------------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[2:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--objectives", nargs="+", default=None, help="objective= options (default: btrl dreamer)")
    parser.add_argument("--behaviors", nargs="+", default=None, help="behavior= options (dreamer_v1, dreamer_v3; "
                        "default: the experiment's own, e.g. dreamer_v3 for cpu_best)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="seeds (default: 0)")
    parser.add_argument("--background", nargs="+", default=None, choices=["builtin", "none"],
                        help="builtin: natural videos; none: clean DMC (tells the agent's faults from the videos'); "
                             "default: builtin")
    parser.add_argument("--steps", type=int, default=None, help="trainer.steps (default: the experiment's)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: runs/learn_check[/<row>])")
    parser.add_argument("--experiment", default=None, help="experiment config (default: cpu; smoke: a dry run)")
    parser.add_argument("--extra", nargs="*", default=None, metavar="OVERRIDE", help="more btrl-train overrides")
    parser.add_argument("--row", default=None, metavar="NAME",
                        help="merge the runs into results/learn_check.json as this row (and their fresh "
                             "evaluations into results/checkpoint_evals.json)")
    parser.add_argument("--label", default=None, help="the row's one-line description (with --row)")
    parser.add_argument("--reproduce", default=None, metavar="ROW",
                        help="train a row of results/learn_check.json again: its experiment, overrides, objectives, "
                             "behaviours, backgrounds and seeds (any of those given here win)")
    parser.add_argument("--results", type=Path, default=ROOT / "results", help="the results folder")
    parser.add_argument("--parallel", action="store_true", help="train up to --jobs runs at once, one core each")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="runs at once with --parallel "
                        "(default: the number of cores)")
    parser.add_argument("--threads", type=int, default=None, choices=range(1, 1025), metavar="N",
                        help="torch threads per run with --parallel (default: OMP_NUM_THREADS if set, else cores / "
                        "--jobs)")
    parser.add_argument("--fresh-episodes", type=int, default=8, metavar="N",
                        help="replay each run's last checkpoint on N fresh episodes per policy (0: skip)")
    parser.add_argument("--fresh-seed", type=int, default=FRESH_SEED, help="eval seed of those episodes")
    parser.add_argument("--fresh-splits", nargs="+", choices=("eval", "train"), default=["eval"], metavar="SPLIT",
                        help="videos of those episodes: eval (held out, the default) and/or train (the training "
                             "videos: does a policy fail on new footage only?)")
    parser.add_argument("--random-episodes", type=int, default=100,
                        help="random-policy episodes per background (cached; rescored only if the cache has fewer)")
    parser.add_argument("--random-cache", type=Path, default=None, help="default: <results>/random_baseline.json")
    parser.add_argument("--rescore-random", action="store_true", help="score the random policy again")
    parser.add_argument("--random-only", action="store_true", help="only score (and cache) the random baseline")
    parser.add_argument("--no-train", action="store_true", help="only score and plot existing runs in --out")
    parser.add_argument("--resume", action="store_true",
                        help="continue the runs in --out that have a checkpoint, keep the finished ones, start "
                             "the rest")
    args = parser.parse_args(argv)
    if args.reproduce:
        reproduce(args)
    defaults = {"objectives": ["btrl", "dreamer"], "seeds": [0], "background": ["builtin"], "experiment": "cpu",
                "extra": []}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.behaviors is None:  # every run names its behaviour, so a preset's own must not be overridden by a default
        args.behaviors = [experiment_behavior(args.experiment)]
    if args.out is None:
        args.out = ROOT / "runs" / "learn_check" / (args.row or "")
    args.random_cache = args.random_cache or args.results / "random_baseline.json"
    return args


def reproduce(args: argparse.Namespace) -> None:
    """Fill what --reproduce ROW leaves unset from the row's entry in the results."""
    from btrl.analysis import results

    data = results.load("learn_check", args.results)
    if args.reproduce not in data["rows"]:
        raise SystemExit(f"learn_check: no row {args.reproduce!r} in {args.results / 'learn_check.json'}; rows: "
                         + ", ".join(data["rows"]))
    meta = data["rows"][args.reproduce]
    runs = [r for r in data["runs"] if r["row"] == args.reproduce]
    found = {"objectives": [r["objective"] for r in runs], "behaviors": [r["behavior"] for r in runs],
             "seeds": [r["seed"] for r in runs], "background": [r["background"] for r in runs]}
    for key, values in found.items():
        if getattr(args, key) is None:
            setattr(args, key, list(dict.fromkeys(values)))
    args.experiment = args.experiment or meta["experiment"]
    args.extra = meta["extra"] if args.extra is None else args.extra
    args.steps = args.steps or meta.get("steps")


def main(argv: list[str] | None = None) -> int:
    from btrl.analysis import results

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

    row = args.row or args.reproduce or out.name
    rows = result_runs(runs, row, seconds)
    fresh = (fresh_evaluations(runs, rows, args.fresh_episodes, args.fresh_seed, tuple(args.fresh_splits))
             if args.fresh_episodes else [])
    print_summary(rows, random, fresh)
    meta = {"label": args.label or f"`experiment={args.experiment}`" + "".join(f" `{e}`" for e in args.extra),
            "experiment": args.experiment, "extra": args.extra, "steps": args.steps, "cpu": cpu_name(),
            "precision": precision_of(runs[0].dir), "cores": os.cpu_count()}
    if args.reproduce and not args.label:
        meta["label"] = results.load("learn_check", args.results)["rows"][args.reproduce]["label"]
    header = {"schema": "results/README.md#learn_checkjson", "task": TASK, "goal_ratio": GOAL,
              "last_evals": LAST_EVALS, "plateau": list(PLATEAU)}
    # This check's own copy beside its runs (what --no-train rescores), in the results' schema.
    results.save("learn_check", {**header, "rows": {row: meta}, "runs": rows}, out)
    results.save("checkpoint_evals", {"schema": "results/README.md#checkpoint_evalsjson", "rows": fresh}, out)
    random_mean = random[args.background[0]]["mean"]
    learncheck.plot_curves(rows, random_mean, out / "learn_check.png", title=meta["label"])
    learncheck.plot_finals(rows, random_mean, out / "learn_check_finals.png", title=meta["label"])
    print(f"wrote {out / 'learn_check.png'}, {out / 'learn_check_finals.png'} and {out / 'learn_check.json'}")
    if args.row:
        data = results.load("learn_check", args.results) if (args.results / "learn_check.json").exists() else header
        data = {**header, **data}
        known = data.get("rows", {}).get(row)
        if known is not None:  # more seeds of a row: the same settings, and the row keeps its description
            if (known["experiment"], known["extra"], known.get("steps")) != (args.experiment, args.extra, args.steps):
                raise SystemExit(f"learn_check: row {row!r} ran experiment={known['experiment']} with "
                                 f"{known['extra']}, not experiment={args.experiment} with {args.extra}; "
                                 "give another --row name")
            meta = {**meta, **{k: v for k, v in known.items() if k in ("label", "cpu", "precision", "cores")},
                    **({"label": args.label} if args.label else {})}
        data["rows"] = {**data.get("rows", {}), row: meta}
        results.save("learn_check", data, args.results)
        key = RESULT_KEY
        results.merge_rows("learn_check", rows, key=key, directory=args.results, list_key="runs")
        results.merge_rows("checkpoint_evals", fresh, key=lambda r: (r["row"], r["seed"], r["policy"], r["run"],
                                                                      r["eval_seed"], r.get("split", "eval")),
                           directory=args.results, header={"schema": "results/README.md#checkpoint_evalsjson"})
        print(f"merged row {row!r} into {args.results / 'learn_check.json'} and checkpoint_evals.json")
    passed = all(learncheck.final(r["evals"]) >= GOAL * random[r["background"]]["mean"] for r in rows)
    return 0 if passed else 1


def RESULT_KEY(run: dict) -> tuple:
    """What identifies a run in results/learn_check.json: its row, policy, groups and seed."""
    return run["row"], run["policy"], run["objective"], run["behavior"], run["background"], run["seed"]


def cpu_name() -> str:
    """The CPU's model name and whether it computes bf16 (what a figure's speed and precision depend on)."""
    import torch

    from btrl.precision import cpu_model, native_bf16

    name = cpu_model()
    return f"{name} ({'bf16 hardware' if native_bf16(torch.device('cpu')) else 'no bf16 hardware'})"


def precision_of(run_dir: Path) -> str:
    """The precision a run trained in, from its run.json (written at start), else its config's setting."""
    info = run_dir / "run.json"
    if info.exists():
        precision = json.loads(info.read_text()).get("precision")
        if precision:
            return str(precision)
    from btrl.restore import run_config

    return str(run_config(run_dir).trainer.precision)


if __name__ == "__main__":
    sys.exit(main())
