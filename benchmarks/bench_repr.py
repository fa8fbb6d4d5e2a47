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

Merges its rows (one per variant x task x background x seed x probe target, with the update count) into
results/representation.json and draws this call's rows in runs/bench_repr/representation.png; `make figures`
draws the docs' figure from every row.

  python benchmarks/bench_repr.py                      # the default grid (README table)
  python benchmarks/bench_repr.py --quick              # tiny grid, seconds (used by the tests)
  python benchmarks/bench_repr.py --variants dreamer "btrl_prior:objective=btrl,objective.target=prior"
  python benchmarks/bench_repr.py --variants "oracle_w10:objective=none,state_supervision=10"   # the ceiling
  python benchmarks/bench_repr.py --report-only         # the report from the runs already done
  python benchmarks/bench_repr.py --probe-at 500 1000 2000 5000   # curves: one run to 5000, probed at each
  python benchmarks/bench_repr.py --policy-run runs/cpu_best_s0   # + probe sets that run's actor plays
  python benchmarks/bench_repr.py --ablations --tasks cheetah_run --backgrounds builtin --updates 2000

Curves (`--probe-at N ...`): each variant x seed is trained once, to the largest N, and the same world model is
probed after each listed update count (rows carry `updates`; `run_updates` is the run's length). Its first N
updates are those of a run of N updates (same seed, same batches), so a curve's point replaces a point run's
row of the same count. Figure per task x background: <figure>_curves_<task>_<background>.png (plot_curves).

A long run survives a stop: every `--checkpoint-every` updates (250) it saves its model, optimiser, RNG streams and
the rows probed so far under <cache>/checkpoints/, and the same call made again continues each unfinished run from
its last checkpoint with the updates it would have made anyway (finished runs are skipped via the partial file, and
with `--skip-stored` via the results file, which gets each run's rows as it finishes).

Probe datasets (`data` in the rows): `random`, the held random actions above, and with `--policy-run RUN_DIR`
(a trained run of the task, e.g. experiment=cpu_best) `policy:<run name>`: probe-train and probe-test episodes
in which that run's actor (its evaluation policy) acts on the *clean* frames of the same physics while the
episodes record the natural frames (info["clean_obs"] of btrl.envs.natural), so the probes also see the states a
competent policy visits (swing-up, balance). The world model always trains on the random `wm` episodes; each
run is probed on every dataset. A policy dataset's cache folder names the run and its checkpoint's env step.

`--controls W ...` (default 15 50) adds, per task x background x dataset, the state probe's model-free control
`actions@W`: a ridge probe from the last W actions alone (btrl.analysis.probes.action_control), seconds on the
cached datasets; the printed table reads every state R² against the best of them (`--controls` alone: none).
`--reward-scales 1 100` runs every variant at each reward-loss scale (`<label>_r100`: model.reward_scale=100).
`--ablations` adds the report's three BTRL ablations (ABLATIONS: BT weight, λ, projection size, one key changed at a
time) and, after the run, their figure <figure>_ablation_<updates>.png with the report's findings marked; a
reward scale or a policy dataset is the setting a row of panels is measured in, with `none` of that setting as
its floor.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import signal
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402,F401  (this checkout's src first on sys.path, also for the spawned workers)
import numpy as np  # noqa: E402

from btrl.analysis import results  # noqa: E402
from btrl.analysis.representation import (REPORT_ABLATIONS, ablation_points, ablation_table, coverage,  # noqa: E402
                                          curves, plot, plot_ablations, plot_curves, probe_of, table)

ROOT = Path(__file__).resolve().parents[1]
FIGURE = ROOT / "runs" / "bench_repr" / "representation.png"  # this call's rows; the docs' figure: btrl-report
CONF = ROOT / "conf"
DEFAULT_VARIANTS = ("dreamer", "cvrl", "btrl")
DEFAULT_CONTROLS = (15, 50)
# `--ablations`: the report's three BTRL ablations (ch. 5.3) asked of the latent. Each value of one key with the
# others at the report's optima (REPORT_ABLATIONS, conf/objective/btrl.yaml's defaults), so the optimum is the
# plain `btrl` run and shared by the three axes.
ABLATIONS = {"weight": (0.001, 0.01, 0.1, 1.0, 10.0), "lambd": (0.001, 0.01, 0.1), "proj_dim": (200, 1000)}
ABLATION_LABELS = {"weight": "w", "lambd": "lambda", "proj_dim": "proj"}


def REPR_KEY(row: dict) -> tuple:
    """What identifies a probe row in the results file: the probe and the run's length, so that a curve's run
    probed at N keeps the row of a run of N updates beside its own (tables and figures pick one:
    btrl.analysis.representation.one_per_probe)."""
    return (*probe_of(row), row.get("run_updates") or row.get("updates"))


# The dataset settings of every row made before rows named theirs (`dataset`): all were made at the defaults.
DEFAULT_DATASET = "ep1000_20x6"


def dataset_settings(args: argparse.Namespace) -> str:
    """The random dataset's size, as its cache folder and its rows' `dataset` name it: env steps per episode,
    world-model episodes x probe episodes."""
    return f"ep{args.episode_length}_{args.wm_episodes}x{args.probe_episodes}"


def _probe_key(row: dict) -> tuple:
    """What identifies one probe of one training run (a row of the partial or the results file)."""
    return (row["variant"], tuple(row["overrides"]), row["task"], row["background"], row["seed"],
            row.get("run_updates", row["updates"]), row["updates"], row.get("data", "random"),
            row.get("dataset", DEFAULT_DATASET))


def _job_keys(job: tuple) -> set[tuple]:
    """The probes a job makes: one per update count in its probe_at and probe dataset."""
    label, overrides, task, background, seed, _, probe_sets, args = job
    return {(label, tuple(overrides), task, background, seed, max(args.probe_at), n, data, dataset_settings(args))
            for n in args.probe_at for data, _ in probe_sets}


def checkpoint_path(job: tuple) -> Path:
    """Where a job's run keeps its checkpoint (--checkpoint-every) until its rows are in the partial file: named by
    everything that makes the run, so a changed variant, dataset, quick size or probe schedule never resumes it."""
    import hashlib

    label, overrides, task, background, seed, directory, probe_sets, args = job
    identity = json.dumps([label, overrides, task, background, seed, directory, probe_sets, args.probe_at,
                           args.quick, args.model_overrides])
    digest = hashlib.sha1(identity.encode()).hexdigest()[:10]
    return Path(args.cache) / "checkpoints" / f"{label}_{task}_{background}_s{seed}_{digest}.pt"


def with_reward_scales(variants: list[tuple[str, list[str]]], scales: list[float]) -> list[tuple[str, list[str]]]:
    """Every variant at every reward-loss scale: scale 1 as given, scale S as `<label>_r<S>` + model.reward_scale=S."""
    out = []
    for label, overrides in variants:
        for scale in scales:
            if scale == 1:
                out.append((label, overrides))
            else:
                out.append((f"{label}_r{scale:g}", [*overrides, f"model.reward_scale={scale:g}"]))
    return out


def grid_variants(args: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """(label, overrides) of every variant this call trains: each at each reward scale, --model-overrides joining
    its own so that they are in its rows' `overrides` like any other."""
    return [(label, [*overrides, *args.model_overrides])
            for label, overrides in with_reward_scales([parse_variant(v) for v in args.variants], args.reward_scales)]


def check_labels(variants: list[tuple[str, list[str]]], out: Path) -> None:
    """Refuse a variant whose label the results file already has with other overrides: its rows would replace those
    (rows are keyed by label), so a changed --model-overrides or reward scale would overwrite another study's rows."""
    path = Path(out)
    if not path.exists():
        return
    stored: dict[str, set[tuple[str, ...]]] = {}
    for row in results.load(path.stem, path.parent).get("rows", []):
        stored.setdefault(row["variant"], set()).add(tuple(row.get("overrides", [])))
    for label, overrides in variants:
        other = stored.get(label, set()) - {tuple(overrides)}
        if other:
            raise SystemExit(f"bench_repr: error: {path} has variant {label!r} with overrides {list(min(other))}; "
                             f"this call gives it {overrides}. Name this one differently ('name:override,...') "
                             f"or give another --out")


def ablation_variants() -> list[str]:
    """`--ablations`' variants: `btrl` (every key at the report's optimum) and `btrl_<key><value>` per other value."""
    out = ["btrl"]
    for key, values in ABLATIONS.items():
        best = REPORT_ABLATIONS[key][0]
        out += [f"btrl_{ABLATION_LABELS[key]}{v:g}:objective=btrl,objective.{key}={v:g}" for v in values if v != best]
    return out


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
    """The random-action dataset of a task x background: `wm`, `probe_train`, `probe_test`."""
    return cache / f"{task}_{background}_{dataset_settings(args)}"


def policy_of(run_dir: str | Path) -> dict:
    """What a probe dataset of `run_dir`'s actor is keyed by: its run name, task, env settings, checkpoint."""
    import hashlib

    from btrl.callbacks import load_checkpoint
    from btrl.restore import run_config

    run_dir = Path(run_dir).resolve()
    cfg = run_config(run_dir)
    checkpoint = load_checkpoint(run_dir)
    if checkpoint is None:
        raise SystemExit(f"bench_repr: error: --policy-run {run_dir} has no readable checkpoint")
    env_step = int(checkpoint["counters"]["env_step"])
    digest = hashlib.sha1(f"{run_dir}|{env_step}".encode()).hexdigest()[:8]
    return {"run": str(run_dir), "name": run_dir.name, "data": f"policy:{run_dir.name}", "env_step": env_step,
            "task": str(cfg.task.name), "trained_background": str(cfg.background.source),
            "size": int(cfg.env.size), "action_repeat": int(cfg.env.action_repeat),
            "key": f"policy-{run_dir.name}-step{env_step}-{digest}"}


def policy_dir(cache: Path, task: str, background: str, args: argparse.Namespace, policy: dict) -> Path:
    """A policy dataset (`probe_train`, `probe_test`): the random dataset's key + the run and its checkpoint."""
    return cache / f"{dataset_dir(cache, task, background, args).name}_{policy['key']}"


def collect_policy_episodes(env, n: int, seed: int, agent, actor_obs: str | None) -> list[dict]:
    """`n` episodes of the run's actor (its evaluation policy); episode i resets with and seeds torch by seed + i,
    so a set is the same on every call. actor_obs: the info key of the frames the actor sees (None: the obs)."""
    import torch

    from btrl.probe import collect_episodes

    episodes = []
    for i in range(n):
        with torch.random.fork_rng():
            torch.manual_seed(seed + i)
            episodes += collect_episodes(env, 1, "actor", seed + i, agent, actor_obs=actor_obs)
    return episodes


def build_dataset(job: tuple) -> str:
    """Collect (once) the world-model, probe-train and probe-test episodes of one task x background; with a
    policy, only the probe sets, played by that run's actor on the clean frames."""
    import torch

    from btrl.envs import make_env
    from btrl.probe import collect_episodes
    from btrl.replay import EpisodeReplay

    task, background, directory, args, policy = job
    directory = Path(directory)
    if (directory / "done").exists():
        return str(directory)
    torch.set_num_threads(1)
    start = time.perf_counter()
    kwargs = dict(task=task, background=background, episode_length=args.episode_length, size=64,
                  action_repeat=2, mask="segmentation" if background != "none" else "none")
    sets = {"wm": ("train", args.wm_episodes, 0), "probe_train": ("train", args.probe_episodes, 50_000),
            "probe_test": ("eval", args.probe_episodes, 60_000)}
    agent = None
    if policy is not None:
        from btrl.restore import restore_run

        del sets["wm"]  # the world model trains on the random dataset's episodes
        restored = restore_run(policy["run"])
        if restored.env_step != policy["env_step"]:  # a run still training wrote a newer checkpoint meanwhile
            raise RuntimeError(f"{policy['run']}: checkpoint at env step {restored.env_step}, not "
                               f"{policy['env_step']}; run the benchmark again")
        agent = restored.agent
    returns = {}
    for name, (split, n, seed) in sets.items():
        env = make_env(split=split, seed=seed, **kwargs)
        natural = background != "none"
        if natural:
            env.clean_obs_in_info = True  # the actor sees the clean render, the episode keeps the natural one
        try:
            replay = EpisodeReplay(directory / name, capacity_frames=10**9)
            if replay.total_episodes:  # a half-written set from an interrupted run: start it over
                for path in (directory / name).glob("*.npz"):
                    path.unlink()
                replay = EpisodeReplay(directory / name, capacity_frames=10**9)
            if agent is None:
                episodes = collect_episodes(env, n, "held", seed=seed)
            else:
                episodes = collect_policy_episodes(env, n, seed, agent, "clean_obs" if natural else None)
            for episode in episodes:
                replay.add_episode(episode)
            returns[name] = [float(ep["reward"].sum()) for ep in episodes]
        finally:
            env.close()
    if policy is not None:
        (directory / "policy.json").write_text(json.dumps({**policy, "returns": returns}, indent=1) + "\n")
        print(f"  {policy['data']} on {task} {background}: episode returns "
              + ", ".join(f"{name} {np.mean(r):.1f}" for name, r in returns.items()), flush=True)
    (directory / "done").write_text(f"{time.perf_counter() - start:.1f} s\n")
    return str(directory)


def load_set(directory: Path, name: str) -> list[dict]:
    from btrl.replay import EpisodeReplay

    replay = EpisodeReplay(directory / name, capacity_frames=10**9)
    replay.load()
    return replay.episodes()


# ------------------------------------------------------------------------------------------- one run
def train_world_model(world_model, replay, updates: int, batch: int, length: int, lr: float, eps: float,
                      clip: float, precision: str, seed: int, state_supervision: float = 0.0,
                      on_update: Callable[[int, list[float]], None] | None = None, checkpoint: Path | None = None,
                      checkpoint_every: int = 0, extra: dict | None = None,
                      terms: list[dict[str, float]] | None = None) -> list[float]:
    """Offline world-model training on `replay` as the Trainer does it; returns the model loss per update.

    state_supervision > 0: the oracle (split_state_supervision); its head's MSE on the state, standardised
    with the replay's statistics, is added with that weight and its head is trained with the model.
    on_update(n, losses): called after update n (1-based), e.g. to probe the model there; it must leave the
    model's weights and the RNGs the training draws from alone.
    checkpoint, checkpoint_every: after every `checkpoint_every`-th update (and its on_update) the model, optimiser,
    losses, both RNG streams and `extra` (the caller's own state, e.g. the rows probed so far) go to `checkpoint`;
    a call that finds the file continues from it (restoring `extra` in place), with the updates an uninterrupted
    run would have made. The caller deletes it once the run's results are safe.
    terms: a list the scalar metrics of every update are appended to (`loss/objective`, `loss/reward`, `loss/kl`,
    the objective's own terms, ...), checkpointed with the rest, so that a probe can say what the loss was made of.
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
    losses: list[float] = []
    if checkpoint is not None and checkpoint.exists():
        saved = torch.load(checkpoint, weights_only=False)
        world_model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        if head is not None:
            head.load_state_dict(saved["head"])
        losses = saved["losses"]
        torch.set_rng_state(saved["torch_rng"])
        replay.sampling_state = saved["replay_rng"]
        if extra is not None:
            extra.clear()
            extra.update(saved["extra"])
        if terms is not None:  # checkpoints from before the field have none: their updates are not in it
            terms[:] = saved.get("terms", [])
        print(f"  resuming {checkpoint.name} at update {len(losses)} of {updates}", flush=True)
    for _ in range(len(losses), updates):
        data = {k: torch.as_tensor(v) for k, v in replay.sample(batch, length, keys=keys).items()}
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss, metrics, post = world_model.loss(data)
            if head is not None:
                target = (data["state"] - state_mean) / state_std  # (B, T, S)
                loss = loss + state_supervision * (head(post.feat).float() - target).pow(2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.float().backward()
        torch.nn.utils.clip_grad_norm_(params, clip)
        if torch.isfinite(loss):
            optimizer.step()
        losses.append(float(loss.detach()))
        if terms is not None:
            terms.append({k: float(v) for k, v in metrics.items() if torch.is_tensor(v) and v.numel() == 1})
        if on_update is not None:
            on_update(len(losses), losses)
        n = len(losses)
        if checkpoint is not None and checkpoint_every and n % checkpoint_every == 0 and n < updates:
            checkpoint.parent.mkdir(parents=True, exist_ok=True)
            saved = {"model": world_model.state_dict(), "optimizer": optimizer.state_dict(),
                     "head": None if head is None else head.state_dict(), "losses": losses,
                     "torch_rng": torch.get_rng_state(), "replay_rng": replay.sampling_state, "extra": extra or {},
                     "terms": terms or []}
            torch.save(saved, checkpoint.with_suffix(".tmp"))
            checkpoint.with_suffix(".tmp").replace(checkpoint)  # whole or not at all, if killed while writing
    return losses


def _row(label: str, overrides: list[str], task: str, background: str, seed: int, data: str, target: str,
         r: dict, **extra) -> dict:
    """One row of results/representation.json from a probe's result `r`."""
    return {"variant": label, "overrides": overrides, "task": task, "background": background, "seed": seed,
            "data": data, "target": target, "feature": r["feature"], "r2_mean": r["r2_mean"], "r2": r["r2"],
            "skipped": r["skipped"], "alpha": r["alpha"], "target_std": r["target_std"], "n_train": r["n_train"],
            "n_test": r["n_test"], **extra, **({"r2_by_video": r["r2_by_group"]} if "r2_by_group" in r else {})}


def run_one(job: tuple) -> list[dict]:
    """Train one variant on one dataset with one seed to the largest of args.probe_at, probing it on every probe
    dataset after each count there; rows of results/representation.json."""
    import torch
    from hydra.utils import instantiate

    from btrl.analysis.probes import probe_world_model
    from btrl.envs.backgrounds import get_source
    from btrl.precision import resolve_precision
    from btrl.replay import EpisodeReplay

    label, overrides, task, background, seed, directory, probe_sets, args = job
    torch.set_num_threads(1)
    directory = Path(directory)
    state_supervision, hydra_overrides = split_state_supervision(overrides)
    cfg = compose([*hydra_overrides, f"task={task}", f"seed={seed}"])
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
    backgrounds = None if background == "none" else (get_source(background), "train", "eval", 64, 512)
    sets = {data: (load_set(Path(d), "probe_train"), load_set(Path(d), "probe_test")) for data, d in probe_sets}
    counts, run_updates = set(args.probe_at), max(args.probe_at)
    # What a resumed run takes back from its checkpoint: the rows of the counts probed so far, the training time.
    state: dict = {"rows": [], "train_seconds": 0.0}
    clock = {"last": time.perf_counter()}
    terms: list[dict[str, float]] = []  # per update: the loss's terms (train_world_model appends)

    def probe(n: int, losses: list[float]) -> None:
        start = time.perf_counter()
        state["train_seconds"] += start - clock["last"]
        clock["last"] = start
        if n not in counts:
            return
        train_seconds = state["train_seconds"]
        # On a forked torch RNG, and the replay samples from its own generator: the updates after a probe are those
        # of an unprobed run, so a curve's point at n is the model of an n-update run.
        with torch.random.fork_rng():
            results = {data: probe_world_model(world_model, train, test, (1, 15), backgrounds)
                       for data, (train, test) in sets.items()}
        clock["last"] = time.perf_counter()
        probe_seconds = clock["last"] - start
        # What the loss was made of over the last 20 updates: which term a falling probe follows.
        recent = terms[-20:]
        loss_terms = {k: float(np.mean([t[k] for t in recent if k in t])) for k in (recent[-1] if recent else {})}
        for data, by_target in results.items():
            for target, r in by_target.items():
                state["rows"].append(_row(label, overrides, task, background, seed, data, target, r, updates=n,
                                          run_updates=run_updates, final_loss=float(np.mean(losses[-20:])),
                                          train_seconds=train_seconds, probe_seconds=probe_seconds / len(results),
                                          loss_terms=loss_terms, dataset=dataset_settings(args)))
            print(f"  {label:<14} {task:<17} {background:<8} seed {seed} {data} @ {n}: "
                  + "  ".join(f"{target} {r['r2_mean']:.2f}" for target, r in by_target.items()
                              if r["r2_mean"] is not None) + f"  ({train_seconds:.0f} s train)", flush=True)

    # The world model's own eps and clip where a variant sets them (agent.model_eps / model_clip), as the Agent does.
    eps = cfg.agent.adam_eps if cfg.agent.get("model_eps") is None else cfg.agent.model_eps
    clip = cfg.agent.grad_clip if cfg.agent.get("model_clip") is None else cfg.agent.model_clip
    train_world_model(world_model, replay, run_updates, batch, length, cfg.agent.model_lr, eps,
                      clip, resolve_precision(cfg.trainer.precision, torch.device("cpu")), seed,
                      state_supervision, on_update=probe, checkpoint=checkpoint_path(job),
                      checkpoint_every=args.checkpoint_every, extra=state, terms=terms)
    return state["rows"]


def _run_job(job: tuple) -> tuple[tuple, list[dict]]:
    """run_one for the pool, whose results come back in the order they finish: (the job, its rows)."""
    return job, run_one(job)


def control_rows(task: str, background: str, directory: Path, windows: list[int], data: str = "random") -> list[dict]:
    """Rows of the action-history controls (variant `actions@W`, targets state and reward) on one dataset."""
    from btrl.analysis.probes import action_control

    train, test = load_set(directory, "probe_train"), load_set(directory, "probe_test")
    rows = []
    for window in windows:
        for target in ("state", "reward"):
            r = action_control(train, test, window, target)
            rows.append(_row(f"actions@{window}", [], task, background, 0, data, target, r, updates=0,
                             run_updates=0, final_loss=0.0, train_seconds=0.0, probe_seconds=0.0))
            print(f"  actions@{window:<6} {task:<17} {background:<8} {data}: {target} {r['r2_mean']:.2f}", flush=True)
    return rows


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=None,
                        help="objective names or 'label:override,...' (Hydra overrides on experiment=cpu; default "
                             f"{' '.join(DEFAULT_VARIANTS)}, or none with --ablations)")
    parser.add_argument("--ablations", action="store_true",
                        help="add the report's BTRL ablations: " + "; ".join(
                            f"{k} {', '.join(f'{v:g}' for v in vs)}" for k, vs in ABLATIONS.items())
                        + " (the others at the report's optima)")
    parser.add_argument("--reward-scales", nargs="+", type=float, default=[1.0],
                        help="every variant at each model.reward_scale; scale S labels it <label>_r<S> (default 1)")
    parser.add_argument("--tasks", nargs="+", default=["cartpole_swingup", "cheetah_run"])
    parser.add_argument("--backgrounds", nargs="+", default=["none", "builtin"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--updates", type=int, default=None,
                        help="world-model updates per run (default 500; 3 with --quick)")
    parser.add_argument("--probe-at", nargs="+", type=int, default=None, metavar="N",
                        help="curves: train each run to the largest N and probe it after each N (default: "
                             "--updates alone)")
    parser.add_argument("--policy-run", nargs="+", type=Path, default=[], metavar="RUN_DIR",
                        help="trained runs (one per task at most) whose actor, on the clean frames, plays extra "
                             "probe datasets `policy:<run name>` beside the random one")
    parser.add_argument("--wm-episodes", type=int, default=20)
    parser.add_argument("--probe-episodes", type=int, default=6)
    parser.add_argument("--episode-length", type=int, default=1000, help="env steps per episode")
    parser.add_argument("--model-overrides", nargs="*", default=[], help="extra overrides for every variant")
    parser.add_argument("--jobs", type=int, default=2,
                        help="processes, one torch thread each; 0: every run in this process")
    parser.add_argument("--cache", type=Path, default=ROOT / "runs" / "repr_data")
    parser.add_argument("--out", type=Path, default=results.results_dir() / "representation.json",
                        help="the study's results file (rows are merged into it)")
    parser.add_argument("--figure", type=Path, default=FIGURE)
    parser.add_argument("--report-only", action="store_true",
                        help="write the report from the runs already in the partial file (and with --skip-stored the "
                             "results file); train nothing")
    parser.add_argument("--controls", nargs="*", type=int, default=list(DEFAULT_CONTROLS),
                        help="action-history windows W: the model-free control rows actions@W (default 15 50; "
                             "--controls alone: none)")
    parser.add_argument("--checkpoint-every", type=int, default=250, metavar="N",
                        help="each run saves its state to <cache>/checkpoints/ every N updates, and a run of a call "
                             "made again after a crash or a stop continues from there (default 250; 0: never)")
    parser.add_argument("--skip-stored", action="store_true",
                        help="skip the runs whose every probe the --out file already holds (same overrides, run "
                             "length, update counts and datasets): a grid spread over machines or sessions continues "
                             "from its committed results")
    parser.add_argument("--quick", action="store_true", help="tiny model and dataset, a few updates (tests)")
    args = parser.parse_args(argv)
    if args.variants is None:
        args.variants = ["none"] if args.ablations else list(DEFAULT_VARIANTS)
    if args.ablations:
        args.variants = [*args.variants, *ablation_variants()]
    # One run per (label, overrides): a variant given twice, or given and generated, trains once.
    seen: dict[str, list[str]] = {}
    unique = []
    for spec in args.variants:
        label, overrides = parse_variant(spec)
        if label in seen:
            if seen[label] != overrides:
                parser.error(f"variant {label!r} is given twice with different overrides: {seen[label]} and "
                             f"{overrides}")
            continue
        seen[label] = overrides
        unique.append(spec)
    args.variants = unique
    if args.quick:
        args.wm_episodes, args.probe_episodes, args.episode_length = 2, 4, 60
        args.seeds = args.seeds[:1]
    if args.updates is None:
        args.updates = 3 if args.quick else 500
    if args.probe_at is None:
        args.probe_at = [args.updates]
    if args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every must be >= 0 (0: never), got {args.checkpoint_every}")
    if args.jobs < 0:
        parser.error(f"--jobs must be >= 0 (0: in this process), got {args.jobs}")
    if min(args.probe_at) < 1:
        parser.error(f"--probe-at counts must be >= 1, got {args.probe_at}")
    args.probe_at = sorted(set(args.probe_at))
    args.updates = max(args.probe_at)
    return args


def policies_by_task(args: argparse.Namespace) -> dict[str, dict]:
    """--policy-run's runs by task, checked against the grid (task in --tasks, the dataset's frame size and
    action repeat)."""
    out: dict[str, dict] = {}
    for run_dir in args.policy_run:
        policy = policy_of(run_dir)
        if policy["task"] not in args.tasks:
            raise SystemExit(f"bench_repr: error: --policy-run {run_dir} is a {policy['task']} run; --tasks has "
                             f"{' '.join(args.tasks)}")
        if policy["task"] in out:
            raise SystemExit(f"bench_repr: error: two --policy-run runs of {policy['task']}")
        if (policy["size"], policy["action_repeat"]) != (64, 2):
            raise SystemExit(f"bench_repr: error: --policy-run {run_dir} plays {policy['size']} px frames at action "
                             f"repeat {policy['action_repeat']}; the probe datasets are 64 px at action repeat 2")
        out[policy["task"]] = policy
    return out


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    start = time.perf_counter()
    args.started = time.strftime("%Y-%m-%d %H:%M:%S")
    args.call = f"{args.started} pid {os.getpid()}"  # names this call's entry in meta.runs
    datasets = {(t, b): dataset_dir(args.cache, t, b, args) for t in args.tasks for b in args.backgrounds}
    policies = policies_by_task(args)
    # Per task x background, the probe datasets: (data, folder), the random one first.
    probe_sets = {(t, b): [("random", str(d))] + ([(policies[t]["data"], str(policy_dir(args.cache, t, b, args,
                                                                                           policies[t])))]
                                                  if t in policies else [])
                  for (t, b), d in datasets.items()}
    variants = grid_variants(args)
    check_labels(variants, args.out)
    for _, overrides in variants:
        compose(split_state_supervision(overrides)[1])  # a bad override fails here, before anything runs
    # One fresh process per job (a run's memory goes back with it); --jobs 0 runs them in this one, which spares the
    # ~10 s start-up of a worker importing torch, MuJoCo and scikit-learn (the tests' tiny grids; a debugger).
    pool = mp.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) if args.jobs else contextlib.nullcontext()
    # A stop (kill, a batch system's SIGTERM) leaves the `with pool` block as an exception does, which terminates the
    # workers: without this they would train on, orphaned, writing the checkpoints that the next call resumes.
    previous_handler = signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        _train_grid(args, pool, start, datasets, probe_sets, variants, policies)
    finally:
        signal.signal(signal.SIGTERM, previous_handler)


def _train_grid(args: argparse.Namespace, pool, start: float, datasets: dict, probe_sets: dict, variants: list,
                policies: dict) -> None:
    """main's work once the grid is known: the datasets, the runs (in `pool`), the results file, the report."""
    with pool:
        each = pool.imap_unordered if args.jobs else map
        builds = [(t, b, str(d), args, None) for (t, b), d in datasets.items()]
        builds += [(t, b, folder, args, policies[t]) for (t, b), sets in probe_sets.items() for _, folder in sets[1:]]
        print(f"datasets ({len(builds)}) in {args.cache}", flush=True)
        list(each(build_dataset, builds))
        data_seconds = time.perf_counter() - start
        jobs = [(label, overrides, t, b, s, str(datasets[t, b]), probe_sets[t, b], args) for t in args.tasks
                for b in args.backgrounds for s in args.seeds for label, overrides in variants]
        # Every finished run's rows go to <cache>/<out stem>.partial.jsonl at once: an interrupted benchmark, run again
        # with the same arguments, skips the runs whose every probe it has (same variant, overrides, task, background,
        # seed, run length, update count, dataset). They go to the results file at once too, so what a machine
        # finished is safe with it; --skip-stored also skips the runs that file holds (another machine's, say).
        partial = args.cache / f"{args.out.stem}.partial.jsonl"
        rows = [json.loads(line) for line in partial.read_text().splitlines()] if partial.exists() else []
        stored = [r for r in results.load(args.out.stem, args.out.parent).get("rows", [])
                  if "overrides" in r and "updates" in r] if args.skip_stored and args.out.exists() else []
        have, have_stored = {_probe_key(r) for r in rows}, {_probe_key(r) for r in stored}
        todo = [job for job in jobs if not _job_keys(job) <= have | have_stored]
        from_stored = [job for job in jobs if job not in todo and not _job_keys(job) <= have]
        counts = " ".join(map(str, args.probe_at))
        print(f"{len(jobs)} runs of {args.updates} updates, probed at {counts} on "
              f"{len(probe_sets[next(iter(probe_sets))])} dataset(s) ({len(jobs) - len(todo) - len(from_stored)} "
              f"already in {partial.name}" + (f", {len(from_stored)} in {args.out.name}" if args.skip_stored else "")
              + ")", flush=True)
        wanted = set().union(*(_job_keys(job) for job in jobs))
        rows = [r for r in rows if _probe_key(r) in wanted]
        # The results file's rows of the runs skipped for them; a run made again replaces its rows there.
        skipped_for_stored = set().union(*map(_job_keys, from_stored))
        rows += [r for r in stored if _probe_key(r) in skipped_for_stored]
        if args.report_only:  # what the partial file has, without training the rest
            todo = []
        with partial.open("a") as log:
            for job, job_rows in each(_run_job, todo):
                log.write("".join(json.dumps(r) + "\n" for r in job_rows))
                log.flush()
                store(args, job_rows, call_meta(args, rows + job_rows, start, data_seconds, policies, probe_sets))
                checkpoint_path(job).unlink(missing_ok=True)  # its rows are safe: a later call skips the run
                rows += job_rows
    for (task, background), sets in probe_sets.items() if args.controls else ():
        for data, folder in sets:
            rows += control_rows(task, background, Path(folder), args.controls, data)
    rows = list({REPR_KEY(r): r for r in rows}.values())  # a probe once, its latest row (a partial file run twice)
    meta = call_meta(args, rows, start, data_seconds, policies, probe_sets, finished=True)
    path = store(args, rows, meta)
    if not args.report_only:  # every run is in the results file now
        partial.unlink(missing_ok=True)
    seconds = meta["seconds"]
    report(rows, args)
    print(f"\n{len(rows)} rows in {seconds / 60:.1f} min -> {path}, {args.figure}")


def _exit_on_signal(signum: int, frame: types.FrameType | None) -> None:
    """SIGTERM as an exception, so that `with pool` terminates the workers on the way out (exit status 128 + 15)."""
    signal.signal(signum, signal.SIG_IGN)  # a second one must not cut the workers' termination short
    raise SystemExit(128 + signum)


def call_meta(args: argparse.Namespace, rows: list[dict], start: float, data_seconds: float, policies: dict,
              probe_sets: dict, finished: bool = False) -> dict:
    """This call's entry in the results file's meta.runs: its settings, the variants stored so far, and whether it
    finished (an entry with finished false is a call that stopped, or is still running, after those runs)."""
    return {"seconds": time.perf_counter() - start, "dataset_seconds": data_seconds, "jobs": args.jobs,
            "updates": args.updates, "probe_at": args.probe_at, "wm_episodes": args.wm_episodes,
            "probe_episodes": args.probe_episodes, "episode_length": args.episode_length,
            "cpu_count": os.cpu_count(), "date": args.started, "variants": sorted({r["variant"] for r in rows}),
            "controls": list(args.controls), "call": args.call, "finished": finished,
            "policies": [_policy_meta(policies[t], probe_sets[t, b][1][1], b) for t, b in probe_sets if t in policies]}


def store(args: argparse.Namespace, rows: list[dict], meta: dict) -> Path:
    """Merge `rows` into the results file (rows of the same variant, task, background, seed, target, update count and
    dataset are replaced, every other row stays) and put this call's `meta` in meta.runs, in place of the entry an
    earlier store of the same call made."""
    header = {"schema": "results/README.md#representationjson", "meta": {"runs": []}}
    path = results.merge_rows(args.out.stem, rows, key=REPR_KEY, directory=args.out.parent, header=header)
    data = results.load(args.out.stem, args.out.parent)
    runs = data["meta"].setdefault("runs", [])
    mine = [i for i, run in enumerate(runs) if run.get("call") == meta["call"]]
    if mine:
        runs[mine[-1]] = meta
    else:
        runs.append(meta)
    results.save(args.out.stem, data, args.out.parent)
    return path


def _policy_meta(policy: dict, folder: str, background: str) -> dict:
    """A policy dataset's entry in meta.runs: the run, its checkpoint and the returns its actor played."""
    played = json.loads((Path(folder) / "policy.json").read_text())["returns"]
    return {"data": policy["data"], "run": policy["run"], "env_step": policy["env_step"], "task": policy["task"],
            "background": background, "return_mean": {name: float(np.mean(r)) for name, r in played.items()}}


def report(rows: list[dict], args: argparse.Namespace) -> None:
    """This call's figure and tables at its last update count; the curves per task x background with several."""
    last = [r for r in rows if r["updates"] in (0, args.updates)]
    plot(last, args.figure)
    if len(args.probe_at) > 1:
        for task in args.tasks:
            for background in args.backgrounds:
                if not curves(rows, task, background):  # --report-only before any run finished
                    continue
                curve = args.figure.with_name(f"{args.figure.stem}_curves_{task}_{background}.png")
                plot_curves(rows, curve, task, background)
                print(f"curves: {curve}")
    if ablation_points(rows, args.updates):
        ablation = args.figure.with_name(f"{args.figure.stem}_ablation_{args.updates}.png")
        plot_ablations(rows, ablation, args.updates)
        print(f"ablations: {ablation}")
        print(ablation_table(rows, args.updates))
    print(f"at {args.updates} updates:")
    print(table(last, against_controls=bool(args.controls)))
    print()
    print(coverage(last))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    main()
