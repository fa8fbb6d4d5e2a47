"""`make bench-repr`: the representation benchmark. Does the latent state hold the task's state, on clean
and on natural backgrounds, and how much of the background video does it keep?

For each task x background, one offline dataset is collected once and cached (runs/repr_data/): episodes
of 1000 env steps (action repeat 2) under the exploration policy `held` — a uniform random action held
for 1..20 agent steps, which moves the system through its state space (cartpole's pole goes over the
top; a fresh random action per step mostly jitters in place). `--wm-episodes` episodes (training videos)
train the world model; `--probe-episodes` more on the training videos fit the probes and as many on the
eval videos test them. For each variant x seed a world model of experiment=cpu's size (model=small) is
trained on the dataset for `--updates` updates (16 x 32 batches, bf16 autocast, Adam 6e-4, clip 100: the
Trainer's settings) and probed with btrl.analysis.probes (posterior, prior k = 1 and 15 open-loop, reward,
the state on other episodes of the training videos, background leakage). Runs go one per process (`--jobs`,
one torch thread each). A variant with `state_supervision=W` is an oracle: a linear head on the posterior
regresses the state with weight W beside the world-model loss, which bounds what this model and budget can
read through the pixels (split_state_supervision).

Writes benchmarks/repr_results.json (one row per variant x task x background x seed x probe target) and
figures/representation.png.

  python benchmarks/bench_repr.py                      # the default grid (README table)
  python benchmarks/bench_repr.py --quick              # tiny grid, seconds (used by the tests)
  python benchmarks/bench_repr.py --variants dreamer "btrl_prior:objective=btrl,objective.target=prior"
  python benchmarks/bench_repr.py --variants "oracle_w10:objective=none,state_supervision=10"   # the ceiling
  python benchmarks/bench_repr.py --append ...         # add rows to the existing results file
  python benchmarks/bench_repr.py --report-only --append --controls 15 50   # + the action-history controls

`--controls W ...` adds, per task x background, the state probe's model-free control `actions@W`: a ridge
probe from the last W actions alone (btrl.analysis.probes.action_control), seconds on the cached datasets.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402,F401  (this checkout's src first on sys.path, also for the spawned workers)
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "repr_results.json"
FIGURE = ROOT / "figures" / "representation.png"
CONF = ROOT / "conf"
DEFAULT_VARIANTS = ("dreamer", "cvrl", "btrl")
DIVERGED_LOSS = 1e8  # mean world-model loss of the last 20 updates above this (or non-finite): diverged


def _run_key(item: dict | tuple) -> tuple:
    """What identifies one training run, from a result row or a job tuple."""
    if isinstance(item, dict):
        return (item["variant"], tuple(item["overrides"]), item["task"], item["background"], item["seed"],
                item["updates"])
    label, overrides, task, background, seed, _, args = item
    return (label, tuple(overrides), task, background, seed, args.updates)


def parse_variant(spec: str) -> tuple[str, list[str]]:
    """'label:override,override' or a bare objective name -> (label, Hydra overrides)."""
    if ":" not in spec:
        return spec, [f"objective={spec}"]
    label, overrides = spec.split(":", 1)
    overrides = [o for o in overrides.split(",") if o]
    if not any(o.startswith("objective=") for o in overrides):
        overrides.insert(0, f"objective={label}")
    return label, overrides


def split_state_supervision(overrides: list[str]) -> tuple[float, list[str]]:
    """Take the benchmark's own key `state_supervision=W` out of a variant's overrides -> (W, Hydra overrides).

    W > 0 makes the variant an oracle: a linear head on the posterior feature regresses the task's
    (standardised) state with weight W next to the world-model loss, so the latent is told what to hold. Its
    probe says how much state this model size and budget can carry through the pixels at all: the ceiling
    the unsupervised objectives are read against.
    """
    weight, rest = 0.0, []
    for override in overrides:
        if override.startswith("state_supervision="):
            weight = float(override.split("=", 1)[1])
            if weight < 0:
                raise ValueError(f"state_supervision must be >= 0, got {weight}")
        else:
            rest.append(override)
    return weight, rest


def compose(overrides: list[str]):
    """The training config for `overrides` on top of experiment=cpu (the real Hydra composition)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(str(CONF), version_base="1.3"):
        return hydra_compose("config", overrides=["experiment=cpu", *overrides])


# --------------------------------------------------------------------------------------------- datasets
def dataset_dir(cache: Path, task: str, background: str, args: argparse.Namespace) -> Path:
    return cache / f"{task}_{background}_ep{args.episode_length}_{args.wm_episodes}x{args.probe_episodes}"


def build_dataset(job: tuple) -> str:
    """Collect (once) the world-model, probe-train and probe-test episodes of one task x background."""
    from btrl.envs import make_env
    from btrl.probe import collect_episodes
    from btrl.replay import EpisodeReplay

    task, background, directory, args = job
    directory = Path(directory)
    if (directory / "done").exists():
        return str(directory)
    start = time.perf_counter()
    kwargs = dict(task=task, background=background, episode_length=args.episode_length, size=64,
                  action_repeat=2, mask="segmentation" if background != "none" else "none")
    sets = {"wm": ("train", args.wm_episodes, 0), "probe_train": ("train", args.probe_episodes, 50_000),
            "probe_test": ("eval", args.probe_episodes, 60_000)}
    for name, (split, n, seed) in sets.items():
        env = make_env(split=split, seed=seed, **kwargs)
        try:
            replay = EpisodeReplay(directory / name, capacity_frames=10**9)
            if replay.total_episodes:  # a half-written set from an interrupted run: start it over
                for path in (directory / name).glob("*.npz"):
                    path.unlink()
                replay = EpisodeReplay(directory / name, capacity_frames=10**9)
            for episode in collect_episodes(env, n, "held", seed=seed):
                replay.add_episode(episode)
        finally:
            env.close()
    (directory / "done").write_text(f"{time.perf_counter() - start:.1f} s\n")
    return str(directory)


def load_set(directory: Path, name: str) -> list[dict]:
    from btrl.replay import EpisodeReplay

    replay = EpisodeReplay(directory / name, capacity_frames=10**9)
    replay.load()
    return replay.episodes()


# ------------------------------------------------------------------------------------------- one run
def train_world_model(world_model, replay, updates: int, batch: int, length: int, lr: float, eps: float,
                      clip: float, precision: str, seed: int, state_supervision: float = 0.0) -> list[float]:
    """Offline world-model training on `replay` as the Trainer does it; returns the model loss per update.

    state_supervision > 0: the oracle (split_state_supervision); its head's MSE on the state, standardised
    with the replay's statistics, is added with that weight and its head is trained with the model.
    """
    import torch

    from btrl.replay.episodes import KEYS

    torch.manual_seed(seed)
    params = list(world_model.parameters())
    keys, head = KEYS, None
    if state_supervision > 0:
        states = np.concatenate([ep["state"] for ep in replay.episodes()])  # (N, S)
        state_mean = torch.as_tensor(states.mean(0), dtype=torch.float32)
        state_std = torch.as_tensor(states.std(0) + 1e-6, dtype=torch.float32)
        head = torch.nn.Linear(world_model.rssm.feat_dim, states.shape[1])
        params += list(head.parameters())
        keys = (*KEYS, "state")
    optimizer = torch.optim.Adam(params, lr=lr, eps=eps)
    losses = []
    for _ in range(updates):
        data = {k: torch.as_tensor(v) for k, v in replay.sample(batch, length, keys=keys).items()}
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss, _, post = world_model.loss(data)
            if head is not None:
                target = (data["state"] - state_mean) / state_std  # (B, T, S)
                loss = loss + state_supervision * (head(post.feat).float() - target).pow(2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.float().backward()
        torch.nn.utils.clip_grad_norm_(params, clip)
        if torch.isfinite(loss):
            optimizer.step()
        losses.append(float(loss.detach()))
    return losses


def run_one(job: tuple) -> list[dict]:
    """Train one variant on one dataset with one seed, probe it; rows of repr_results.json."""
    import torch
    from hydra.utils import instantiate

    from btrl.analysis.probes import probe_world_model
    from btrl.envs.backgrounds import get_source
    from btrl.precision import resolve_precision
    from btrl.replay import EpisodeReplay

    label, overrides, task, background, seed, directory, args = job
    torch.set_num_threads(1)
    directory = Path(directory)
    state_supervision, hydra_overrides = split_state_supervision(overrides)
    cfg = compose([*hydra_overrides, f"task={task}", f"seed={seed}"] + list(args.model_overrides))
    batch, length = cfg.trainer.batch_size, cfg.trainer.batch_length
    if args.quick:
        cfg.model.update(cnn_depth=4, deter=16, stoch=8, hidden=16, reward_units=16)
        batch, length = 4, 8
    replay = EpisodeReplay(directory / "wm", capacity_frames=10**9, seed=seed)
    replay.load()
    action_dim = int(replay.episodes()[0]["action"].shape[1])
    torch.manual_seed(seed)
    world_model = instantiate(cfg.model)(obs_shape=(3, 64, 64), action_dim=action_dim,
                                         objective=instantiate(cfg.objective))
    start = time.perf_counter()
    losses = train_world_model(world_model, replay, args.updates, batch, length, cfg.agent.model_lr,
                               cfg.agent.adam_eps, cfg.agent.grad_clip,
                               resolve_precision(cfg.trainer.precision, torch.device("cpu")), seed,
                               state_supervision)
    train_seconds = time.perf_counter() - start
    backgrounds = None if background == "none" else (get_source(background), "train", "eval", 64, 512)
    start = time.perf_counter()
    results = probe_world_model(world_model, load_set(directory, "probe_train"), load_set(directory, "probe_test"),
                                (1, 15), backgrounds)
    probe_seconds = time.perf_counter() - start
    rows = []
    for target, r in results.items():
        rows.append({"variant": label, "overrides": overrides, "task": task, "background": background,
                     "seed": seed, "target": target, "feature": r["feature"], "r2_mean": r["r2_mean"],
                     "r2": r["r2"], "skipped": r["skipped"], "alpha": r["alpha"],
                     "target_std": r["target_std"], "n_train": r["n_train"], "n_test": r["n_test"],
                     "updates": args.updates, "final_loss": float(np.mean(losses[-20:])),
                     "train_seconds": train_seconds, "probe_seconds": probe_seconds,
                     **({"r2_by_video": r["r2_by_group"]} if "r2_by_group" in r else {})})
    print(f"  {label:<14} {task:<17} {background:<8} seed {seed}: "
          + "  ".join(f"{r['target']} {r['r2_mean']:.2f}" for r in rows if r["r2_mean"] is not None)
          + f"  ({train_seconds:.0f} s train)", flush=True)
    return rows


def control_rows(task: str, background: str, directory: Path, windows: list[int]) -> list[dict]:
    """Rows of the action-history controls (variant `actions@W`, targets state and reward) on one dataset."""
    from btrl.analysis.probes import action_control

    train, test = load_set(directory, "probe_train"), load_set(directory, "probe_test")
    rows = []
    for window in windows:
        for target in ("state", "reward"):
            r = action_control(train, test, window, target)
            rows.append({"variant": f"actions@{window}", "overrides": [], "task": task, "background": background,
                         "seed": 0, "target": target, "feature": r["feature"], "r2_mean": r["r2_mean"],
                         "r2": r["r2"], "skipped": r["skipped"], "alpha": r["alpha"],
                         "target_std": r["target_std"], "n_train": r["n_train"], "n_test": r["n_test"],
                         "updates": 0, "final_loss": 0.0, "train_seconds": 0.0, "probe_seconds": 0.0})
            print(f"  actions@{window:<6} {task:<17} {background:<8}: {target} {r['r2_mean']:.2f}", flush=True)
    return rows


# ----------------------------------------------------------------------------------------- reporting
def summarize(rows: list[dict]) -> list[dict]:
    """Mean, min and max of r2_mean over seeds, per variant x task x background x target."""
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        if r["r2_mean"] is not None:
            groups.setdefault((r["variant"], r["task"], r["background"], r["target"]), []).append(r["r2_mean"])
    return [{"variant": v, "task": t, "background": b, "target": g, "mean": float(np.mean(x)),
             "min": float(np.min(x)), "max": float(np.max(x)), "seeds": len(x)}
            for (v, t, b, g), x in sorted(groups.items())]


def table(rows: list[dict]) -> str:
    """Markdown table: per variant x task, state R² (posterior, prior k=15) clean / natural, the natural state
    R² on other episodes of the training videos (state_seen), reward R², and leakage."""
    summary = {(s["variant"], s["task"], s["background"], s["target"]): s for s in summarize(rows)}
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    natural = [b for b in dict.fromkeys(r["background"] for r in rows) if b != "none"]

    def cell(v, t, b, g):
        s = summary.get((v, t, b, g))
        return "–" if s is None else f"{s['mean']:.2f} ({s['min']:.2f}–{s['max']:.2f})"

    def diverged(v, t, b):
        # A run whose world-model loss overflowed or blew up (its probes then read a broken latent).
        runs = {(r["seed"], r["final_loss"]) for r in rows if (r["variant"], r["task"], r["background"]) == (v, t, b)}
        return f"{sum(1 for _, loss in runs if not loss < DIVERGED_LOSS)}/{len(runs)}" if runs else "–"

    lines = ["| variant | task | state R² clean | state R² natural | state R² natural, training videos "
             "| state@15 R² clean | state@15 R² natural "
             "| reward R² clean | reward R² natural | leakage R² (background) | diverged runs clean, natural |",
             "|" + "---|" * 11]
    for t in tasks:
        for v in variants:
            if not any(key[:2] == (v, t) for key in summary):  # a variant run on other tasks only
                continue
            nat = natural[0] if natural else "builtin"
            lines.append(f"| {v} | {t} | {cell(v, t, 'none', 'state')} | {cell(v, t, nat, 'state')} | "
                         f"{cell(v, t, nat, 'state_seen')} | "
                         f"{cell(v, t, 'none', 'state@15')} | {cell(v, t, nat, 'state@15')} | "
                         f"{cell(v, t, 'none', 'reward')} | {cell(v, t, nat, 'reward')} | "
                         f"{cell(v, t, nat, 'background')} | {diverged(v, t, 'none')}, {diverged(v, t, nat)} |")
    return "\n".join(lines)


def coverage(rows: list[dict]) -> str:
    """Per task x background: the test targets' per-dim std (mean over dims), so a reader sees the spread."""
    seen = {}
    for r in rows:
        if r["target"] in ("state", "reward"):
            seen[(r["task"], r["background"], r["target"])] = (np.mean(r["target_std"]), np.min(r["target_std"]),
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

    summary = {(s["variant"], s["task"], s["background"], s["target"]): s for s in summarize(rows)}
    # The model-free controls are reference lines on the state panels, not bars.
    controls = list(dict.fromkeys(r["variant"] for r in rows if r["variant"].startswith("actions@")))
    variants = [v for v in dict.fromkeys(r["variant"] for r in rows) if v not in controls]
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
                for style, control in zip(("--", ":", "-."), controls):
                    level = summary.get((control, task, "none", "state"))
                    if level:
                        ax.axhline(level["mean"], color="tab:gray", ls=style, lw=1.2,
                                   label=f"{control}: last {control.split('@')[1]} actions, no model")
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS),
                        help="objective names or 'label:override,...' (Hydra overrides on experiment=cpu)")
    parser.add_argument("--tasks", nargs="+", default=["cartpole_swingup", "cheetah_run"])
    parser.add_argument("--backgrounds", nargs="+", default=["none", "builtin"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--updates", type=int, default=500)
    parser.add_argument("--wm-episodes", type=int, default=20)
    parser.add_argument("--probe-episodes", type=int, default=6)
    parser.add_argument("--episode-length", type=int, default=1000, help="env steps per episode")
    parser.add_argument("--model-overrides", nargs="*", default=[], help="extra overrides for every variant")
    parser.add_argument("--jobs", type=int, default=2, help="processes, one torch thread each")
    parser.add_argument("--cache", type=Path, default=ROOT / "runs" / "repr_data")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--figure", type=Path, default=FIGURE)
    parser.add_argument("--append", action="store_true", help="keep the rows of --out not recomputed now")
    parser.add_argument("--report-only", action="store_true",
                        help="write the report from the runs already in <out>.partial.jsonl; train nothing")
    parser.add_argument("--controls", nargs="*", type=int, default=[],
                        help="action-history windows W: add the model-free control rows actions@W")
    parser.add_argument("--quick", action="store_true", help="tiny model and dataset, a few updates (tests)")
    args = parser.parse_args(argv)
    if args.quick:
        args.updates, args.wm_episodes, args.probe_episodes, args.episode_length = 3, 2, 4, 60
        args.seeds = args.seeds[:1]
    start = time.perf_counter()
    datasets = {(t, b): dataset_dir(args.cache, t, b, args) for t in args.tasks for b in args.backgrounds}
    variants = [parse_variant(v) for v in args.variants]
    for _, overrides in variants:
        compose(split_state_supervision(overrides)[1])  # a bad override fails here, before anything runs
    ctx = mp.get_context("spawn")
    with ctx.Pool(max(1, args.jobs), maxtasksperchild=1) as pool:
        print(f"datasets ({len(datasets)}) in {args.cache}", flush=True)
        pool.map(build_dataset, [(t, b, str(d), args) for (t, b), d in datasets.items()])
        data_seconds = time.perf_counter() - start
        jobs = [(label, overrides, t, b, s, str(datasets[t, b]), args) for t in args.tasks for b in args.backgrounds
                for s in args.seeds for label, overrides in variants]
        # Every finished run's rows go to <out>.partial.jsonl at once: an interrupted benchmark, run again with
        # the same arguments, skips the runs it has (same variant, overrides, task, background, seed, updates).
        partial = args.out.with_suffix(".partial.jsonl")
        rows = [json.loads(line) for line in partial.read_text().splitlines()] if partial.exists() else []
        have = {_run_key(r) for r in rows}
        todo = [job for job in jobs if _run_key(job) not in have]
        print(f"{len(jobs)} runs of {args.updates} updates ({len(jobs) - len(todo)} already in {partial.name})",
              flush=True)
        wanted = {_run_key(job) for job in jobs}
        rows = [r for r in rows if _run_key(r) in wanted]
        if args.report_only:  # what the partial file has, without training the rest
            todo = []
        with partial.open("a") as log:
            for job_rows in pool.imap_unordered(run_one, todo):
                log.write("".join(json.dumps(r) + "\n" for r in job_rows))
                log.flush()
                rows += job_rows
    for (task, background), directory in datasets.items() if args.controls else ():
        rows += control_rows(task, background, Path(directory), args.controls)
    keys = {(r["variant"], r["task"], r["background"], r["seed"]) for r in rows}
    previous = []
    if args.append and args.out.exists():
        previous = [r for r in json.loads(args.out.read_text())["rows"]
                    if (r["variant"], r["task"], r["background"], r["seed"]) not in keys]
    all_rows = previous + rows
    seconds = time.perf_counter() - start
    meta = {"seconds": seconds, "dataset_seconds": data_seconds, "jobs": args.jobs, "updates": args.updates,
            "wm_episodes": args.wm_episodes, "probe_episodes": args.probe_episodes,
            "episode_length": args.episode_length, "cpu_count": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d %H:%M")}
    if args.append and args.out.exists():  # the file's own run stays its meta; this one is listed after it
        old = json.loads(args.out.read_text())["meta"]
        appended = {**meta, "variants": sorted({r["variant"] for r in rows})}
        meta = {**old, "appended": old.get("appended", []) + [appended]}
    report = {"meta": meta, "summary": summarize(all_rows), "rows": all_rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    if not args.report_only:  # every run is in the report now
        args.out.with_suffix(".partial.jsonl").unlink()
    plot(all_rows, args.figure)
    print(table(all_rows))
    print()
    print(coverage(all_rows))
    print(f"\n{len(rows)} rows in {seconds / 60:.1f} min -> {args.out}, {args.figure}")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    main()
