"""`make bench`: update, env and smoke-run timings in one run, merged into results/speed.json.

(a) btrl's full update (world model + actor + critic: forward, one backward, clipping, Adam) for each objective,
(b) the plain update of benchmarks/plain_update.py with the Dreamer objective, the baseline of every update/*
    ratio, (c) env frames/s clean vs natural background (bench_env.run), (d) wall time per 1000 env steps of
    an experiment=smoke run, split into collect / update / log, (e) `--parts cpu_update`: the update at
    experiment=cpu sizes (model=small, its actor and critic, 16 x 32, cartpole's one action), float32 and bf16,
    1 and 2 threads, each against the plain update of the same sizes and threads: rows update/cpu/<variant>/<n>t;
    `--cpu-experiment cpu_best` reads another preset's sizes and behaviour (rows update/cpu_best/...), and
    `--cpu-models dreamer_v3_cpu` also times each variant with that world model: rows
    update/<experiment>/<variant>/<model>/<n>t, a ratio to the preset's own model (model=small) in the same
    variant (objective, precision) and threads,
    (f) `--parts run_cpu`: a real experiment=cpu run of 10k env steps (5k prefill + 300 updates), its wall time
    split into collect / update / evaluate / log / other: rows run/cpu_10k/<phase> (`--run-repeats` runs).

Updates are timed round-robin (each repeat times every variant once), so load from other processes on a
shared CPU hits all variants alike; `ratio_paired` is the median of the per-repeat ratios, each repeat's pair
timed back to back. A variant is `objective[:precision][:compile]`, e.g. `btrl:bf16:compile`;
`plain` is the baseline. Default: Dreamer v1 sizes, batch 50 x 50, 64 px, 2 threads, 1 warm-up + 3 repeats.
`--quick`: small sizes, for a check that everything runs. `--device cuda` runs the updates on a GPU.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _common import print_table, row, row_machine, save_rows, with_machine  # noqa: E402
from bench_model import CONF, build, fake_batch  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

import plain_update  # noqa: E402
from btrl.agent import Agent  # noqa: E402
from btrl.precision import native_bf16  # noqa: E402

# The fast path as recommended: bf16 autocast where the CPU or GPU has bf16 matmuls, compiled steps.
DEFAULT_VARIANTS = ("plain", "dreamer", "cvrl", "btrl", "dreamer:bf16", "cvrl:bf16", "btrl:bf16")


def build_agent(objective: str, size: str, image: int, action_dim: int, behavior: dict | None = None,
                compile: bool = False) -> Agent:
    """Agent of conf/model/<size>, conf/objective/<objective>, conf/behavior/dreamer_v1 (+ overrides)."""
    torch.manual_seed(0)
    wm = build(size, objective, action_dim, image)
    cfg = OmegaConf.merge(OmegaConf.load(CONF / "behavior" / "dreamer_v1.yaml"), behavior or {})
    return Agent(wm, instantiate(cfg)(feat_dim=wm.rssm.feat_dim, action_dim=action_dim), compile=compile)


def preset_config(experiment: str, overrides: list[str] = (), choices: bool = False):
    """The composed config of `experiment=<experiment>` (+ overrides), as btrl-train composes it; with
    `choices`, (config, the groups' chosen options: model, behavior, objective, ...)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=[f"experiment={experiment}", *overrides], return_hydra_config=choices)
    if not choices:
        return cfg
    picked = OmegaConf.to_container(cfg.hydra.runtime.choices)
    del cfg.hydra
    return cfg, picked


def preset_agent(experiment: str, model: str, objective: str, action_dim: int, compile: bool = False) -> Agent:
    """The agent `btrl-train experiment=<experiment> model=<model> objective=<objective>` builds: the preset's
    behaviour and agent settings, with the preset's model settings (e.g. its KL balance) on top of the model's."""
    from btrl.restore import build_agent as config_agent

    torch.manual_seed(0)
    cfg = preset_config(experiment, [f"model={model}", f"objective={objective}", f"agent.compile={compile}"])
    return config_agent(cfg, action_dim)


def _variant_update(variant: str, args: argparse.Namespace, data: dict, model: str | None = None
                    ) -> tuple[Callable[[], object], float]:
    """(update function, seconds its first call took: the compile time, for compiled variants).

    `model`: a conf/model name, built in args.experiment's preset (the cpu_update part); None: args.size with
    conf/behavior/dreamer_v1 (+ args.behavior)."""
    device = torch.device(args.device)
    parts = variant.split(":")
    objective = "dreamer" if parts[0] == "plain" else parts[0]
    precision = "bf16" if "bf16" in parts else "32"
    if model is None:
        agent = build_agent(objective, args.size, args.image, args.action_dim, args.behavior,
                            compile="compile" in parts)
    else:
        agent = preset_agent(args.experiment, built_model(model, args.quick), objective, args.action_dim,
                             compile="compile" in parts)
    if parts[0] == "plain":
        agent, losses_fn = plain_update.plain_copy(agent), None  # plain losses, plain Adam
    else:
        def losses_fn(a, b):
            # As Trainer.update with trainer.precision: autocast around training_step only.
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                return a.training_step(b)[0]
    update = plain_update.make_update(agent.to(device), data, losses_fn)

    def timed() -> None:
        update()
        if device.type == "cuda":
            torch.cuda.synchronize()
    start = time.perf_counter()
    timed()
    return timed, time.perf_counter() - start


def native_variants(variants: list[str], device: str, emulated: bool = False) -> list[str]:
    """The variants `device` runs natively: a bf16 one is skipped, with one printed line, where btrl.precision
    says bf16 is emulated (an AVX2 CPU took 107-153 s per such update, and `make bench` past 20 minutes)."""
    if emulated or native_bf16(torch.device(device)):
        return list(variants)
    kept = []
    for variant in variants:
        if "bf16" in variant.split(":"):
            print(f"skipped {variant}: {device} has no native bf16 (btrl.precision.native_bf16), so it would time "
                  "emulated bf16; --emulated runs it anyway", flush=True)
        else:
            kept.append(variant)
    return kept


def update_rows(args: argparse.Namespace, prefix: str = "update/", suffix: str = "") -> list[dict]:
    """Rows <prefix><variant><suffix> in s/update, ratios to <prefix>plain<suffix>.

    With `args.models` (the cpu_update part: the preset's own model first), each variant is timed with each
    model too: rows <prefix><variant>/<model><suffix> for the models after the first, each a ratio to the
    first model's row of the same variant; `plain` is the first model's only."""
    torch.set_num_threads(args.threads)
    data = {k: v.to(args.device) for k, v in fake_batch(args.batch, args.length, args.image,
                                                        args.action_dim).items()}
    models = getattr(args, "models", None) or [None]
    names, baselines = {}, {}  # (variant, model) -> row name, -> the key of its baseline
    for variant in native_variants(args.variants, args.device, args.emulated):
        for model in models:
            if variant == "plain" and model != models[0]:
                continue
            key = (variant, model)
            names[key] = prefix + variant.replace(":", "/") + ("" if model == models[0] else f"/{model}") + suffix
            baselines[key] = (variant, models[0]) if model != models[0] else (
                None if variant == "plain" else ("plain", models[0]))
    updates, first_call = {}, {}
    for key in names:
        updates[key], first_call[key] = _variant_update(key[0], args, data, key[1])
        print(f"  built {names[key]}: first call {first_call[key]:.1f} s", file=sys.stderr, flush=True)
    for _ in range(args.warmup - 1):
        for fn in updates.values():
            fn()
    times = {key: [] for key in updates}
    for i in range(args.repeats):
        for key, fn in updates.items():  # round-robin: a burst of load hits every variant alike
            start = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - start)
        print(f"  repeat {i + 1}/{args.repeats}: " + ", ".join(f"{names[k]} {t[-1]:.2f}s" for k, t in times.items()),
              file=sys.stderr, flush=True)
    rows = []
    for key, samples in times.items():
        base = baselines[key] if baselines[key] in times else None  # no plain timed: no ratio
        r = row(names[key], samples, "s/update", base and names[base], base and times[base])
        if base:
            # Repeat i of a row and of its baseline ran back to back: their ratio cancels load that drifts over
            # the run, which the ratio of medians (and its min-max over the baseline's median) does not.
            paired = [t / b for t, b in zip(samples, times[base])]
            r.update(ratio_paired=statistics.median(paired), ratio_paired_min=min(paired),
                     ratio_paired_max=max(paired))
        r["updates_per_s"] = 1 / r["median"]
        r["first_call_s"] = first_call[key]
        variant, model = key
        parts = variant.split(":")
        r.update(device=args.device, batch=f"{args.batch}x{args.length}",
                 size=args.size if model is None else built_model(model, args.quick), threads=args.threads,
                 objective="dreamer" if parts[0] == "plain" else parts[0],
                 precision="bf16" if "bf16" in parts else "32", machine=row_machine(args.device))
        if model is not None:
            r.update(experiment=args.experiment, behavior=args.behavior_name)
        rows.append(r)
    return rows


def env_rows(tasks: list[str], steps: int, repeats: int) -> list[dict]:
    """bench_env's rows (env/<task> = natural background, ratio to clean)."""
    import bench_env
    return bench_env.run(tuple(tasks), steps=steps, repeats=repeats)


def collect_rows(args: argparse.Namespace, counts: tuple[int, ...] = (1, 2), steps: int = 100) -> list[dict]:
    """Agent frames/s (env frames incl. action repeat, policy acting) of btrl.collect.Collector per num_envs.

    Rows collect/num_envs_<n>, ratio to num_envs_1; num_envs 1 steps in-process, more use worker processes.
    """
    from btrl.collect import Collector, env_factories, vector_env

    torch.set_num_threads(args.threads)
    agent = build_agent("btrl", args.size, args.image, args.action_dim, args.behavior).to(args.device)
    action_repeat = 2
    rates = {}
    for n in counts:
        fns = env_factories(n, seed=0, task=args.tasks[0], background="builtin", size=args.image,
                            action_repeat=action_repeat)
        collector = Collector(vector_env(fns), agent, args.device, seed=0)
        for _ in range(5):  # warm-up: GL contexts, the first video frames
            collector.step()
        samples = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for _ in range(steps // n):
                collector.step()
            samples.append((steps // n) * n * action_repeat / (time.perf_counter() - start))
        collector.close()
        rates[n] = samples
    return [row(f"collect/num_envs_{n}", rates[n], "frames/s", None if n == counts[0] else
                f"collect/num_envs_{counts[0]}", None if n == counts[0] else rates[counts[0]],
                higher_is_better=True) for n in counts]


# experiment=cpu's update: its sizes come from conf/experiment/cpu.yaml, so the rows follow the config.
CPU_VARIANTS = ("plain", "dreamer", "btrl", "dreamer:bf16", "btrl:bf16", "cvrl:bf16")


# --quick builds each model at its smoke-test size (the rows keep the asked model's name; `size` is the built one).
QUICK_MODELS = {"dreamer_v1": "tiny", "small": "tiny", "dreamer_v3": "dreamer_v3_tiny",
                "dreamer_v3_cpu": "dreamer_v3_tiny"}


def built_model(model: str, quick: bool) -> str:
    return QUICK_MODELS.get(model, model) if quick else model


def cpu_update_args(args: argparse.Namespace, threads: int) -> argparse.Namespace:
    """A copy of `args` with --cpu-experiment's (default experiment=cpu) model, batch, behaviour and image size,
    composed as btrl-train composes it, and cartpole's action dim. `models`: the preset's model, then
    --cpu-models'."""
    cfg, picked = preset_config(args.cpu_experiment, choices=True)
    out = argparse.Namespace(**vars(args))
    out.experiment, out.behavior_name = args.cpu_experiment, picked["behavior"]
    out.models = list(dict.fromkeys([picked["model"], *args.cpu_models]))
    out.size, out.batch, out.length = picked["model"], cfg.trainer.batch_size, cfg.trainer.batch_length
    out.image, out.action_dim, out.threads = cfg.env.size, 1, threads
    out.behavior = OmegaConf.to_container(cfg.behavior)
    out.variants = list(args.cpu_variants)
    if "plain" in out.variants and out.behavior_name != "dreamer_v1":
        # benchmarks/plain_update.py writes Dreamer v1's world model and behaviour losses only.
        print(f"skipped plain: experiment={out.experiment} learns with behavior={out.behavior_name}, and the plain "
              "update is Dreamer v1's (benchmarks/plain_update.py)", flush=True)
        out.variants.remove("plain")
    if args.quick:
        out.size, out.batch, out.length = built_model(out.size, True), 4, 8
    return out


def cpu_update_rows(args: argparse.Namespace) -> list[dict]:
    """update/<experiment>/<variant>[/<model>]/<n>t rows for n in --cpu-threads, each with its own baseline."""
    rows = []
    for threads in args.cpu_threads:
        print(f"experiment={args.cpu_experiment} update, {threads} thread(s)", file=sys.stderr, flush=True)
        rows += update_rows(cpu_update_args(args, threads), prefix=f"update/{args.cpu_experiment}/",
                            suffix=f"/{threads}t")
    return rows


def smoke_rows(device: str, steps: int | None = None) -> list[dict]:
    """experiment=smoke in-process; seconds per 1000 env steps in collect / update / log (trainer methods timed)."""
    phases, _ = timed_run(["experiment=smoke", f"device={device}"] + ([f"trainer.steps={steps}"] if steps else []))
    per_k = 1000 / phases.pop("env_steps")
    phases.pop("evaluate")  # counted in "other" here, as before
    other = phases.pop("wall") - sum(phases.values())
    rows = [row(f"smoke/{phase}", [seconds * per_k], "s/1k_steps") for phase, seconds in phases.items()]
    rows.append(row("smoke/other", [other * per_k], "s/1k_steps"))  # eval, checkpoints
    return rows


def run_cpu_rows(args: argparse.Namespace) -> list[dict]:
    """run/cpu_10k/<phase>: seconds of a real experiment=cpu run of 10k env steps (cartpole), per phase.

    One torch thread (as the learn check runs it). The split is the one first measured by hand: wall =
    collect (env + policy) + update (incl. its logging) + evaluate (incl. its video frames) + other.
    """
    steps = 1000 if args.quick else 10_000
    overrides = ["experiment=cpu", "task=cartpole_swingup", f"trainer.steps={steps}", f"device={args.device}"]
    if args.quick:
        overrides += ["model=tiny", "trainer.prefill=500", "trainer.train_every=250", "trainer.batch_size=4",
                      "trainer.batch_length=8", "callbacks.evaluate.every=500", "callbacks.evaluate.episodes=1"]
    torch.set_num_threads(1)
    samples: dict[str, list[float]] = {}
    for i in range(args.run_repeats):
        phases, updates = timed_run(overrides)
        phases.pop("env_steps")
        phases["other"] = phases["wall"] - sum(v for k, v in phases.items() if k != "wall")
        for phase, seconds in phases.items():
            samples.setdefault(phase, []).append(seconds)
        print(f"  run {i + 1}/{args.run_repeats}: " + ", ".join(f"{k} {v:.1f}s" for k, v in phases.items())
              + f" ({updates} updates)", file=sys.stderr, flush=True)
    name = "run/cpu_1k_quick" if args.quick else "run/cpu_10k"
    return [row(f"{name}/{phase}", s, "s/run", None if phase == "wall" else f"{name}/wall",
                None if phase == "wall" else samples["wall"]) for phase, s in samples.items()]


def timed_run(overrides: list[str]) -> tuple[dict[str, float], int]:
    """Train in-process with the trainer's phases timed -> ({collect, update, log, evaluate, wall, env_steps}
    in seconds, updates); update excludes its logging, which is counted in log."""
    from hydra import compose, initialize_config_dir

    from btrl.train import build as build_run
    from btrl.trainer import Trainer

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=overrides + ["callbacks.progress=null"])
    spent = {"collect": 0.0, "update": 0.0, "log": 0.0, "evaluate": 0.0}

    def timing(phase: str, method: Callable) -> Callable:
        def wrapper(self, *a, **kw):
            start = time.perf_counter()
            try:
                return method(self, *a, **kw)
            finally:
                spent[phase] += time.perf_counter() - start
        return wrapper

    patched = {"_collect_step": "collect", "update": "update", "_log_update": "log", "evaluate": "evaluate"}
    originals = {name: getattr(Trainer, name) for name in patched}
    try:
        for name, phase in patched.items():
            setattr(Trainer, name, timing(phase, originals[name]))
        with tempfile.TemporaryDirectory() as run_dir:
            trainer, agent, train_env, eval_env, replay, loggers, _ = build_run(cfg, Path(run_dir))
            trainer.set_seed(cfg.seed)
            start = time.perf_counter()
            try:
                trainer.fit(agent, train_env, eval_env, replay, loggers, run_dir, cfg.env.action_repeat)
            finally:
                train_env.close()
                eval_env.close()
            wall = time.perf_counter() - start
    finally:
        for name, method in originals.items():
            setattr(Trainer, name, method)
    spent["update"] -= spent["log"]  # _log_update runs inside update()
    return {**spent, "wall": wall, "env_steps": trainer.env_step}, trainer.update_step


def _print_summary(rows: list[dict]) -> None:
    """Ratios with their spread, and the speed goals."""
    for r in rows:
        if r["name"].startswith("update/") and r["ratio"] is not None:
            print(f"{r['name']:28s} ratio to {r['baseline']}: median {r['ratio']:.3f} "
                  f"(min {r['ratio_min']:.3f}, max {r['ratio_max']:.3f}); {r['updates_per_s']:.3f} updates/s; "
                  f"first call {r['first_call_s']:.1f} s")
            if "ratio_paired" in r:
                print(f"{'':28s} per-repeat ratio: median {r['ratio_paired']:.3f} "
                      f"(min {r['ratio_paired_min']:.3f}, max {r['ratio_paired_max']:.3f}), {r['n']} repeats")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and few steps: a check that it runs")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    parser.add_argument("--parts", nargs="+", default=["update", "env", "collect", "smoke"],
                        choices=["update", "env", "collect", "smoke", "cpu_update", "run_cpu"])
    parser.add_argument("--cpu-variants", nargs="+", default=list(CPU_VARIANTS),
                        help="variants of --parts cpu_update")
    parser.add_argument("--cpu-threads", type=int, nargs="+", default=[1, 2], help="threads of --parts cpu_update")
    parser.add_argument("--cpu-experiment", default="cpu", metavar="PRESET",
                        help="the preset (conf/experiment) whose model, batch and behaviour --parts cpu_update "
                             "times, e.g. cpu_best; its rows are update/<PRESET>/...")
    parser.add_argument("--cpu-models", nargs="*", default=[], metavar="MODEL",
                        help="conf/model names --parts cpu_update also times each variant with (e.g. "
                             "dreamer_v3_cpu), each a ratio to the preset's own model in the same variant")
    parser.add_argument("--run-repeats", type=int, default=1, help="runs of --parts run_cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1, help="untimed calls per variant (>= 1, the first)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tasks", nargs="+", default=["cheetah_run"])
    parser.add_argument("--env-steps", type=int, default=50)
    parser.add_argument("--no-save", action="store_true", help="print only; leave results/speed.json alone")
    parser.add_argument("--emulated", action="store_true",
                        help="also time bf16 variants where bf16 is emulated (skipped by default: minutes each)")
    args = parser.parse_args(argv)
    args.size, args.batch, args.length, args.image, args.action_dim, args.behavior = (
        "dreamer_v1", 50, 50, 64, 6, None)
    if args.quick:
        args.size, args.batch, args.length, args.image = "tiny", 8, 10, 64
        args.behavior = {"horizon": 5, "actor_units": 32, "actor_layers": 2, "critic_units": 32,
                         "critic_layers": 2}
        args.repeats, args.env_steps = min(args.repeats, 2), 20
    return args


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    rows: list[dict] = []
    if "update" in args.parts:
        rows += update_rows(args)
    if "env" in args.parts:
        rows += env_rows(args.tasks, args.env_steps, args.repeats)
    if "collect" in args.parts:
        rows += collect_rows(args, steps=20 if args.quick else 100)
    if "smoke" in args.parts:
        rows += smoke_rows(args.device if args.device != "cpu" else "cpu", 200 if args.quick else None)
    if "cpu_update" in args.parts:
        rows += cpu_update_rows(args)
    if "run_cpu" in args.parts:
        rows += run_cpu_rows(args)
    with_machine(rows)
    print_table(rows)
    _print_summary(rows)
    if not args.no_save and not args.quick:
        save_rows(rows)
    return rows


if __name__ == "__main__":
    main()
