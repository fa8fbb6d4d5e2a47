"""Does it learn? BTRL and Dreamer at `experiment=cpu` on cartpole_swingup against a random policy.

`make learn-check` (run by hand, not a test; 25-35 min per objective on one core, both at once with --parallel).
Each objective trains in turn through the real CLI into <out>/<objective>; a random policy is scored on the
same eval env (the runs' own config: eval videos, same seed offset as the trainer's eval env). Prints each
objective's final eval return (mean of its last 2 evaluations) against random, with the ratio (goal >= 3), and writes
<out>/learn_check.png (curves, random dotted) and <out>/learn_check.json. Exit status 1 if any objective
misses the goal.

  python benchmarks/learn_check.py                                    # the real check
  python benchmarks/learn_check.py --experiment smoke --steps 400     # seconds: does the script work
  python benchmarks/learn_check.py --parallel --steps 40000           # both at once, one core each
  python benchmarks/learn_check.py --no-train                         # score and plot existing runs
  python benchmarks/learn_check.py --background none --out runs/lc_clean   # clean DMC: the agent alone
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

ROOT = Path(__file__).resolve().parents[1]
TASK, GOAL, LAST_EVALS = "cartpole_swingup", 3.0, 2


def train(run_dirs: dict[str, Path], args: argparse.Namespace) -> dict[str, float]:
    """Fresh runs through `python -m btrl.train` (old run directories are removed); seconds per objective.

    One after another with every core each, or with --parallel all at once, each with its share of the cores.
    """
    threads = max(1, (os.cpu_count() or 1) // len(run_dirs)) if args.parallel else None
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    jobs = {}
    for objective, run_dir in run_dirs.items():
        if run_dir.exists():
            shutil.rmtree(run_dir)  # a leftover replay or checkpoint would turn this into a resume
        command = [sys.executable, "-m", "btrl.train", f"experiment={args.experiment}", f"objective={objective}",
                   f"task={TASK}", f"background={args.background}", f"hydra.run.dir={run_dir}"]
        command += [f"trainer.steps={args.steps}"] if args.steps else []
        command += args.extra
        print("$", " ".join(command), flush=True)
        start = time.perf_counter()
        proc = subprocess.Popen(command, cwd=ROOT, env=env)
        jobs[objective] = (proc, start)
        if not args.parallel:
            jobs[objective] = (proc.wait(), time.perf_counter() - start)
    seconds = {}
    for objective, (proc, start) in jobs.items():
        if args.parallel:
            proc, start = proc.wait(), time.perf_counter() - start
        if proc != 0:
            raise SystemExit(f"learn_check: the {objective} run failed (exit {proc})")
        seconds[objective] = start
    return seconds


def random_returns(cfg: DictConfig, episodes: int) -> list[float]:
    """Returns of uniform random actions on the eval env the run `cfg` was evaluated on."""
    from btrl.envs import make_env

    env = make_env(task=cfg.task.name, background=cfg.background.source, split="eval", seed=cfg.seed + 10_000,
                   mask=cfg.background.mask, grayscale=cfg.background.grayscale, **cfg.env)
    env.action_space.seed(cfg.seed)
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


def run_config_time(run_dir: Path) -> float:
    """Seconds the run's metrics file spans (for runs trained earlier)."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return json.loads(lines[-1])["time"] if lines else 0.0


def run_config(run_dir: Path) -> DictConfig:
    return OmegaConf.load(run_dir / ".hydra" / "config.yaml")


def summarise(run_dirs: dict[str, Path], random: list[float], seconds: dict[str, float], background: str) -> dict:
    """Final return per objective (mean of its last evals) and its ratio to the random policy's mean."""
    from btrl.analysis import final_returns, load_runs

    finals = final_returns(load_runs(list(run_dirs.values())), last=LAST_EVALS).set_index("run")
    random_mean = float(np.mean(random))
    summary = {"task": TASK, "background": background, "goal_ratio": GOAL, "last_evals": LAST_EVALS,
               "random": {"mean": random_mean, "std": float(np.std(random)), "episodes": len(random)},
               "objectives": {}}
    for objective, run_dir in run_dirs.items():
        final = float(finals.loc[str(run_dir), "return"])
        ratio = final / random_mean if random_mean > 0 else float("nan")
        summary["objectives"][objective] = {
            "run_dir": str(run_dir), "env_steps": int(finals.loc[str(run_dir), "step"]), "final_return": final,
            "ratio_to_random": ratio, "passed": bool(ratio >= GOAL), "train_seconds": round(seconds[objective], 1)}
    return summary


def plot(run_dirs: dict[str, Path], random_mean: float, path: Path) -> None:
    from btrl.analysis import load_runs, plot_returns

    fig = plot_returns(load_runs(list(run_dirs.values())))
    (ax,) = [ax for ax in fig.axes if ax.get_visible()]  # one task, one panel
    ax.axhline(random_mean, color="black", ls=":", lw=1.2, label="random policy")
    for legend in list(fig.legends):  # redraw the figure's legend with the random line in it
        legend.remove()
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=3, frameon=False)
    fig.savefig(path, dpi=120, bbox_inches="tight")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objectives", nargs="+", default=["btrl", "dreamer"])
    parser.add_argument("--steps", type=int, default=None, help="trainer.steps (default: the experiment's)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "learn_check")
    parser.add_argument("--background", default="builtin", choices=["builtin", "none"],
                        help="builtin: the check; none: clean DMC, to tell the agent from the backgrounds")
    parser.add_argument("--experiment", default="cpu", help="experiment config (smoke: a quick dry run)")
    # Random returns spread widely (std ≈ 30): on cartpole_swingup the first 5 episodes average 53, the first 10 37.5.
    parser.add_argument("--random-episodes", type=int, default=20)
    parser.add_argument("--parallel", action="store_true",
                        help="train the objectives at once, each with cores / objectives threads")
    parser.add_argument("--no-train", action="store_true", help="only score and plot existing runs in --out")
    parser.add_argument("--extra", nargs="*", default=[], metavar="OVERRIDE", help="more btrl-train overrides")
    args = parser.parse_args(argv)

    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    run_dirs = {objective: out / objective for objective in args.objectives}
    if args.no_train:
        seconds = {objective: float(run_config_time(d)) for objective, d in run_dirs.items()}
    else:
        seconds = train(run_dirs, args)
    configs = [run_config(d) for d in run_dirs.values()]
    assert all(c.env == configs[0].env and c.background == configs[0].background for c in configs)
    random = random_returns(configs[0], args.random_episodes)
    background = str(configs[0].background.source)
    summary = summarise(run_dirs, random, seconds, background)
    summary.update(experiment=args.experiment, steps=args.steps, extra=args.extra)

    print(f"\n{TASK} ({background} backgrounds), final eval return = mean of the last {LAST_EVALS} evaluations")
    print(f"{'random policy':14s} {summary['random']['mean']:9.1f} ± {summary['random']['std']:.1f} "
          f"({len(random)} episodes)")
    for objective, row in summary["objectives"].items():
        verdict = "ok" if row["passed"] else f"below the goal of {GOAL:g}x"
        print(f"{objective:14s} {row['final_return']:9.1f}   {row['ratio_to_random']:5.2f}x random   {verdict}  "
              f"({row['env_steps']} env steps, {row['train_seconds'] / 60:.1f} min)")
    plot(run_dirs, summary["random"]["mean"], out / "learn_check.png")
    (out / "learn_check.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out / 'learn_check.png'} and {out / 'learn_check.json'}")
    return 0 if all(row["passed"] for row in summary["objectives"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
