"""`make gpu-check`: what a GPU owner needs to know about btrl on this machine, in one run (<= 7 min on an H100).

Prints and saves results/gpu_check.json: the machine (device, GPU, driver, GL renderer); updates/s of the real
Trainer.update at batch 50 x 50 for dreamer, cvrl, btrl and btrl_r2 in fp32, bf16 and compiled (agent.compile),
and of the DreamerV3 presets (experiment=dreamer_v3, r2dreamer: the v3 world model, batch 16 x 64) in bf16;
host syncs per non-logging update; env frames/s with clean and natural backgrounds; a 20k-env-step run of the
main job (full size, natural cheetah_run) with its phase split and the time it projects for 1M env steps.

`make gpu-check DRY=1` (--dry): the same script at tiny sizes on the CPU (<= 3 min), saved to a temporary file.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _common import machine as cpu_machine  # noqa: E402
from _common import print_table, row  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

OBJECTIVES = ("dreamer", "cvrl", "btrl", "btrl_r2")
VARIANTS = ("fp32", "bf16", "compile")
# Presets timed besides the objectives, in bf16: the DreamerV3 world model at its S size. --dry: the tiny v3 model.
PRESETS = ("dreamer_v3", "r2dreamer")
DRY_PRESETS = {"dreamer_v3": ["model=dreamer_v3_tiny", "behavior=dreamer_v3", "objective=dreamer"],
               "r2dreamer": ["model=dreamer_v3_tiny", "behavior=dreamer_v3", "objective=btrl_r2"]}
ACTION_DIM = 6  # cheetah_run's
# Ops that copy a device value to the host: each one waits for the device to finish (a host sync on CUDA).
SYNC_OPS = {torch.ops.aten._local_scalar_dense.default, torch.ops.aten.item.default}


class CountSyncs(TorchDispatchMode):
    """Counts the ATen ops in SYNC_OPS dispatched inside the block (tests/test_gpu_path.py uses it too)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in SYNC_OPS:
            self.count += 1
        return func(*args, **(kwargs or {}))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def driver_version() -> str | None:
    """The NVIDIA driver's version (nvidia-smi), None without one."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return out.strip().splitlines()[0] if out.strip() else None


def machine(device: torch.device) -> dict:
    """Device, GPU, driver, torch/CUDA versions, bf16 support and MuJoCo's GL renderer."""
    from btrl.envs import make_env
    from btrl.precision import native_bf16
    from btrl.train import gl_renderer

    info = {"device": str(device), "gpu": None, "gpu_capability": None, "gpu_memory_gb": None,
            "driver": driver_version(), "torch": torch.__version__, "cuda": torch.version.cuda,
            "native_bf16": native_bf16(device), "cpu": cpu_machine(), "mujoco_gl": os.environ.get("MUJOCO_GL"),
            "egl_device_id": os.environ.get("MUJOCO_EGL_DEVICE_ID")}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info.update(gpu=props.name, gpu_capability=f"{props.major}.{props.minor}",
                    gpu_memory_gb=round(props.total_memory / 2**30, 1))
    env = make_env("cheetah_run", background="none", size=64)
    try:
        info["gl_renderer"] = gl_renderer(env)  # an NVIDIA GPU through EGL, or Mesa's software llvmpipe
    finally:
        env.close()
    return info


def compose(overrides: list[str]):
    """The run config of `overrides` (conf/config.yaml), as btrl-train composes it."""
    from btrl.config_checks import check_overrides

    return check_overrides(overrides)


def update_trainer(overrides: list[str], variant: str, device: torch.device):
    """A Trainer whose `update()` is the run's (sample, autocast, one backward, clip, fused Adam, skip on the
    device), on a fixed replay-shaped batch."""
    from bench_model import fake_batch

    from btrl.restore import build_agent
    from btrl.trainer import Trainer

    cfg = compose(overrides)
    torch.manual_seed(0)
    agent = build_agent(cfg, ACTION_DIM)
    if variant == "compile":
        agent.compile_steps()
    trainer = Trainer(device=str(device), precision="bf16" if variant == "bf16" else "32", log_every=10**9,
                      batch_size=cfg.trainer.batch_size, batch_length=cfg.trainer.batch_length)
    trainer.agent = agent.to(trainer.device)
    trainer.optimizers = agent.configure_optimizers()
    batch = fake_batch(cfg.trainer.batch_size, cfg.trainer.batch_length, cfg.env.size, ACTION_DIM)
    trainer.replay = types.SimpleNamespace(sample=lambda b, t: batch)
    trainer.loggers = types.SimpleNamespace(log_scalars=lambda *a, **k: None, log_image=lambda *a, **k: None)
    trainer.run_dir = Path(tempfile.gettempdir())
    return trainer


def update_rows(args: argparse.Namespace, device: torch.device) -> list[dict]:
    """update/<objective>/<variant> and update/<preset>/bf16: seconds per update (updates/s beside), first call
    (compile) and host syncs."""
    import warnings

    jobs = [(f"update/{objective}/{variant}", args.base + [f"objective={objective}"], variant)
            for objective in args.objectives for variant in args.variants
            if not (variant == "compile" and args.compile_objectives and objective not in args.compile_objectives)]
    for preset in args.presets:
        overrides = args.base + DRY_PRESETS[preset] if args.dry else [f"experiment={preset}", "task=cheetah_run"]
        jobs.append((f"update/{preset}/bf16", overrides, "bf16"))
    rows = []
    for name, overrides, variant in jobs:
        trainer = update_trainer(overrides, variant, device)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            start = time.perf_counter()
            trainer.update()  # the first call: compiles, creates the Adam state
            _sync(device)
            first_call = time.perf_counter() - start
            for _ in range(args.warmup - 1):
                trainer.update()
        # MaybeCompiled's warning when a compiled step fell back to eager (forward or backward).
        fallbacks = [str(w.message) for w in caught if str(w.message).startswith("btrl: torch.compile of")]
        syncs = None
        if variant != "compile":  # a dispatch mode runs compiled graphs differently: counted eagerly only
            with CountSyncs() as counter:
                trainer.update()
            syncs = counter.count
        _sync(device)
        samples = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for _ in range(args.updates):
                trainer.update()
            _sync(device)
            samples.append((time.perf_counter() - start) / args.updates)
        trainer._sync_health(check=False)
        r = row(name, samples, "s/update")
        r.update(updates_per_s=1 / r["median"], first_call_s=first_call, host_syncs_per_update=syncs,
                 precision=trainer.precision, compile_fallbacks=fallbacks, skipped=trainer._skipped,
                 batch=f"{trainer.batch_size}x{trainer.batch_length}")
        rows.append(r)
        print(f"  {r['name']}: {r['updates_per_s']:.2f} updates/s, first call {first_call:.1f} s, "
              f"host syncs/update {syncs}" + "".join(f"; {m}" for m in fallbacks), flush=True)
        del trainer
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rows


def run_check(args: argparse.Namespace, device: torch.device) -> dict:
    """A real run of the main job for `args.run_steps` env steps, its phases, and the 1M-env-step projection.

    Projection: collection, logging and the rest per env step, updates per update (train_ratio's count at 1M),
    evaluations per evaluation; the prefill's random-action steps make the collect part slightly optimistic.
    """
    from bench_all import timed_run

    from btrl.trainer import Trainer

    overrides = args.run_base + [f"trainer.steps={args.run_steps}", f"device={device}"]
    cfg = compose(overrides)
    phases, updates = timed_run(overrides)
    steps = phases.pop("env_steps")
    wall = phases.pop("wall")
    phases["other"] = wall - sum(phases.values())
    every = cfg.callbacks.evaluate.every if cfg.callbacks.get("evaluate") else None
    evaluations = steps // every if every else 0
    target = args.project_to
    counting = Trainer(steps=target, prefill=cfg.trainer.prefill, train_every=cfg.trainer.train_every,
                       train_ratio=cfg.trainer.train_ratio, pretrain=cfg.trainer.pretrain, device="cpu")
    target_updates = counting.total_updates
    projected = {
        "collect": phases["collect"] / steps * target,
        "update": phases["update"] / max(updates, 1) * target_updates,
        "evaluate": phases["evaluate"] / evaluations * (target // every) if evaluations else 0.0,
        "log": phases["log"] / steps * target,
        "other": phases["other"] / steps * target,
    }
    return {"overrides": overrides, "env_steps": steps, "updates": updates, "evaluations": evaluations,
            "wall_s": wall, "phases_s": phases, "phase_share": {k: v / wall for k, v in phases.items()},
            "updates_per_s": updates / phases["update"] if phases["update"] else None,
            "env_steps_per_s_collecting": steps / phases["collect"] if phases["collect"] else None,
            "projection": {"env_steps": target, "updates": target_updates, "phases_s": projected,
                           "hours": sum(projected.values()) / 3600}}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry", action="store_true", help="tiny sizes on the CPU; saved to a temporary file")
    parser.add_argument("--device", default=None, help="default: cuda (cpu with --dry)")
    parser.add_argument("--objectives", nargs="+", default=list(OBJECTIVES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--presets", nargs="*", default=list(PRESETS), choices=PRESETS,
                        help="presets whose update is timed in bf16 too (none: a bare --presets)")
    parser.add_argument("--updates", type=int, default=None, help="updates per timed repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=3, help="untimed updates per variant (>= 1)")
    parser.add_argument("--env-steps", type=int, default=None, help="agent steps per env timing")
    parser.add_argument("--run-steps", type=int, default=None, help="env steps of the run (default 20000)")
    parser.add_argument("--project-to", type=int, default=1_000_000, help="env steps the run is projected to")
    parser.add_argument("--out", default=None, help="the results folder (default results/; --dry: a temp folder)")
    args = parser.parse_args(argv)
    args.device = args.device or ("cpu" if args.dry else "cuda")
    # The updates at Dreamer v1's sizes (batch 50 x 50, 64 px), what the main job trains; --dry: experiment=smoke's.
    args.base = ["task=cheetah_run"] + (["experiment=smoke"] if args.dry else [])
    args.run_base = ["task=cheetah_run", "background=builtin"] + (["experiment=smoke"] if args.dry else [])
    # Compiling takes a minute per agent on a CPU: --dry compiles one objective only.
    args.compile_objectives = args.objectives[:1] if args.dry else None
    args.updates = args.updates or (2 if args.dry else 20)
    args.env_steps = args.env_steps or (20 if args.dry else 500)
    args.run_steps = args.run_steps or (400 if args.dry else 20_000)
    if args.dry:
        args.repeats, args.warmup = min(args.repeats, 2), min(args.warmup, 1)
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    from btrl.analysis import results
    from btrl.train import render_on_training_gpu

    render_on_training_gpu(args.device)  # before anything imports dm_control: EGL renders on the training GPU
    device = torch.device(args.device)
    start = time.perf_counter()
    info = machine(device)
    print("machine: " + ", ".join(f"{k} {v}" for k, v in info.items() if v is not None), flush=True)
    if device.type == "cpu" and not args.dry:
        print("gpu_check: no GPU (device cpu); full sizes on a CPU take hours: use --dry", file=sys.stderr)
    print("updates (Trainer.update on a fixed batch):", flush=True)
    rows = update_rows(args, device)
    import bench_env

    print("env frames/s (64 px, action repeat 2, random actions):", flush=True)
    env_rows = bench_env.run(("cheetah_run",), steps=args.env_steps, repeats=2 if args.dry else 3)
    rows += env_rows
    print(f"a {args.run_steps}-env-step run of the main job (natural cheetah_run):", flush=True)
    run = run_check(args, device)
    data = {"schema": "results/README.md#gpu_checkjson", "dry": args.dry, "machine": info,
            "wall_s": time.perf_counter() - start, "run": run, "rows": rows}
    print_table(rows)
    print("run phases (s): " + ", ".join(f"{k} {v:.1f}" for k, v in run["phases_s"].items())
          + f"; wall {run['wall_s']:.1f} s, {run['updates']} updates, {run['env_steps']} env steps")
    projection = run["projection"]
    print(f"projected for {projection['env_steps']} env steps ({projection['updates']} updates): "
          f"{projection['hours']:.2f} h (" + ", ".join(f"{k} {v / 3600:.2f} h" for k, v in
                                                        projection["phases_s"].items()) + ")")
    out = args.out if args.out is not None else (tempfile.mkdtemp(prefix="gpu_check_") if args.dry else None)
    data["wall_s"] = time.perf_counter() - start
    path = results.save("gpu_check", data, directory=out)
    print(f"gpu_check: {data['wall_s']:.0f} s; saved {path}")
    return data


if __name__ == "__main__":
    main()
