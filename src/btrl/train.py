"""Hydra entry point `btrl-train`: build every part from the config and hand them to the Trainer.

This is the only module that reads the config; every part below it receives plain arguments.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shlex
import shutil
import sys
import warnings
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from btrl.config_checks import (check_disk_space, check_overrides, check_run_dir, config_groups,
                                resume_differences, validate)
from btrl.errors import ConfigError

log = logging.getLogger("btrl.train")
# What experiment=cpu costs, said the same way here, in the README and in conf/experiment/cpu.yaml (tested):
# the learn check's 50k env steps took 28 min (BTRL) and 36 min (Dreamer) on one core of this project's machine.
CPU_RUN_TIME = "about 30-45 min on one CPU core"

# A resumed run writes into its own directory and leaves the .hydra files of its first start alone.
OmegaConf.register_new_resolver("btrl_run_dir", lambda resume, default: resume or default, replace=True)
OmegaConf.register_new_resolver("btrl_output_subdir", lambda resume: None if resume else ".hydra",
                                replace=True)


def _resume_config(run_dir: Path, cfg: DictConfig) -> None:
    """Refuse a resume whose config differs from the run's in a way that matters."""
    saved_path = check_run_dir(run_dir) / ".hydra" / "config.yaml"
    diffs = resume_differences(OmegaConf.load(saved_path), cfg)
    if diffs:
        raise ConfigError(f"resume={run_dir}: the config differs from the run's in what matters: "
                          + " | ".join(diffs))


def _instantiate(node: DictConfig, **kwargs):
    """hydra's instantiate, with a ConfigError raised inside a constructor passed on as itself."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as error:
        if isinstance(error.__cause__, ConfigError):
            raise error.__cause__ from None
        raise ConfigError(str(error).strip().splitlines()[0]) from error


def _job_label(cfg: DictConfig) -> str | None:
    """'job 3: btrl cheetah_run s1' for a multirun job (its progress bar and log say which job), else None."""
    from hydra.types import RunMode

    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return None
    return f"job {hydra_cfg.job.num}: {hydra_cfg.runtime.choices.get('objective')} {cfg.task.name} s{cfg.seed}"


def _set_aside_later_episodes(replay, checkpoint: dict) -> None:
    """Move the episodes finished after the checkpoint out of the replay: the resumed run collects those env
    steps again, and training on both would give it more data than its env-step count says."""
    # Older checkpoints do not store the file index: their episode count is it, unless a resume once started over.
    first = checkpoint.get("replay", {}).get("next_index", checkpoint["counters"]["episodes"])
    step = checkpoint["counters"]["env_step"]
    moved = replay.set_aside(first, f"after_step_{step}")
    if moved:
        log.info(f"resume: {len(moved)} episode(s) finished after the checkpoint at env step {step} set aside in "
                 f"{moved[0].parent} (kept, not trained on)")


def build(cfg: DictConfig, run_dir: Path, label: str | None = None):
    """Environments, agent, replay, trainer and loggers for `cfg`; nothing has stepped yet."""
    from btrl.callbacks import load_checkpoint
    from btrl.collect import env_factories, vector_env
    from btrl.envs import make_env
    from btrl.loggers import JsonlLogger, Loggers, TensorBoardLogger
    from btrl.replay import EpisodeReplay

    from btrl.restore import build_agent, env_kwargs_of

    env_kwargs = env_kwargs_of(cfg)

    # The parts that need no simulator first, so their bad input fails before an EGL context exists.
    callbacks = [_instantiate(c) for c in cfg.callbacks.values() if c is not None]
    trainer = _instantiate(cfg.trainer, _partial_=True)(device=cfg.device, callbacks=callbacks, label=label)
    envs = []
    try:
        # Training envs as a vector env: one in this process, or trainer.num_envs worker processes.
        envs.append(vector_env(env_factories(cfg.trainer.num_envs, seed=cfg.seed, split="train", **env_kwargs)))
        envs.append(make_env(split="eval", seed=cfg.seed + 10_000, **env_kwargs))
        train_env, eval_env = envs
        action_dim = int(train_env.single_action_space.shape[0])
        agent = build_agent(cfg, action_dim, instantiate=_instantiate)
        replay = EpisodeReplay(run_dir / "episodes", capacity_frames=cfg.replay.capacity_frames, seed=cfg.seed)
        checkpoint = load_checkpoint(run_dir) if cfg.resume else None
        if checkpoint:
            _set_aside_later_episodes(replay, checkpoint)
        replay.load()
        # Without a readable checkpoint a resume starts over on the reloaded episodes: old metrics are dropped.
        resume_step = checkpoint["counters"]["env_step"] if checkpoint else (0 if cfg.resume else None)
        loggers = Loggers([TensorBoardLogger(run_dir / "tb", resume_step),
                           JsonlLogger(run_dir / "metrics.jsonl", resume_step)])
        envs.append(loggers)  # closed on a failure below
        run_config = OmegaConf.to_container(cfg, resolve=True)
        for node in cfg.logger.values():  # logger=wandb
            if node is not None:
                loggers.loggers.append(_instantiate(node)(run_dir=run_dir, config=run_config))
        envs.pop()
    except BaseException:
        for opened in envs:
            opened.close()
        raise
    return trainer, agent, train_env, eval_env, replay, loggers, checkpoint


def gl_renderer(env) -> str:
    """GL_RENDERER of the env's render context (an NVIDIA GPU through EGL, or Mesa's software `llvmpipe`);
    `unknown (MUJOCO_GL=...)` where the context cannot be asked."""
    try:
        from OpenGL import GL

        with env.unwrapped.physics.contexts.gl.make_current() as ctx:
            name = ctx.call(GL.glGetString, GL.GL_RENDERER)
        return name.decode() if isinstance(name, bytes) else str(name)
    except Exception:  # no GL context (a stub env), or PyOpenGL without the backend: say what was asked for
        return f"unknown (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')})"


def render_on_training_gpu(device: str) -> str | None:
    """MuJoCo's EGL renders on the GPU that trains (MUJOCO_EGL_DEVICE_ID, unless set); returns its value.

    Called before anything imports dm_control (validate does, for the task names): its EGL display is made then.
    """
    from btrl.envs.dmc import render_on_gpu
    from btrl.trainer import resolve_device

    try:
        resolved = resolve_device(str(device))
    except RuntimeError as error:  # not a device name torch knows
        raise ConfigError(f"device={device}: {str(error).splitlines()[0] if str(error) else error!r}") from None
    return render_on_gpu((resolved.index or 0) if resolved.type == "cuda" else None)


def describe_hardware(trainer, eval_env) -> dict:
    """What this run computes and renders on: device, GPU, precision, torch/CUDA versions, GL renderer."""
    device = trainer.device
    info = {"device": str(device), "precision": trainer.precision, "torch": torch.__version__,
            "cuda": torch.version.cuda, "mujoco_gl": os.environ.get("MUJOCO_GL"),
            "egl_device_id": os.environ.get("MUJOCO_EGL_DEVICE_ID"), "gl_renderer": gl_renderer(eval_env)}
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        info.update({"gpu": torch.cuda.get_device_name(device), "gpu_capability": f"{major}.{minor}",
                     "tf32": trainer.tf32, "cudnn_benchmark": trainer.cudnn_benchmark})
    else:
        info.update({"gpu": None, "gpu_capability": None, "torch_threads": torch.get_num_threads()})
    return info


def _quiet_third_party_logs() -> None:
    # dm_control and PyOpenGL log at INFO on every start (backend choice, a MuJoCo deprecation notice).
    logging.getLogger("absl").setLevel(logging.ERROR)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)


def _remove_stray_run_dir(run_dir: Path) -> None:
    """After a config error, remove what this start made (.hydra/, train.log, ...) if nothing else is there."""
    made = {".hydra", "train.log", "run.json", "episodes", "tb", "metrics.jsonl", "wandb", "wandb_id"}
    if not run_dir.is_dir() or any(p.name not in made for p in run_dir.iterdir()):
        return
    if any((run_dir / "episodes").glob("*.npz")) if (run_dir / "episodes").is_dir() else False:
        return
    logging.shutdown()  # closes train.log
    shutil.rmtree(run_dir, ignore_errors=True)
    parent = run_dir.parent
    if re.fullmatch(r"\d{4}-\d{2}-\d{2}", parent.name) and not any(parent.iterdir()):
        parent.rmdir()  # the date folder of the default runs/<date>/<time>_... layout, if now empty


def resume_command(run_dir: Path) -> str:
    """The command that continues a run: its saved overrides are reloaded, so nothing else is needed."""
    return f"btrl-train resume={shlex.quote(str(run_dir))}"


def run(cfg: DictConfig) -> Path:
    """Validate, build and train; returns the run directory."""
    from btrl.trainer import seed_everything

    _quiet_third_party_logs()
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        render_on_training_gpu(cfg.device)
        validate(cfg)
        if cfg.resume:
            run_dir = Path(cfg.resume)
            _resume_config(run_dir, cfg)
        check_disk_space(cfg, run_dir)
        if not torch.cuda.is_available() and cfg.device == "auto" and cfg.model.deter >= 200:
            print("btrl: no GPU found; a full-size run wants one. For a small model sized for a CPU "
                  f"({CPU_RUN_TIME} for its 50k env steps), add experiment=cpu.", file=sys.stderr)
        run_dir.mkdir(parents=True, exist_ok=True)
        run_info = {"objective": HydraConfig.get().runtime.choices.get("objective"), "task": cfg.task.name,
                    "background": str(cfg.background.source), "seed": cfg.seed}
        (run_dir / "run.json").write_text(json.dumps(run_info) + "\n")
        seed_everything(cfg.seed)  # before build: the initial weights come from torch's RNG
        trainer, agent, train_env, eval_env, replay, loggers, checkpoint = build(cfg, run_dir, _job_label(cfg))
    except ConfigError:
        if not cfg.resume:
            _remove_stray_run_dir(run_dir)
        raise
    # What ran where: a resumed run records the machine of its latest start.
    hardware = describe_hardware(trainer, eval_env)
    (run_dir / "run.json").write_text(json.dumps({**run_info, **hardware}) + "\n")
    log.info("hardware: " + ", ".join(f"{k} {v}" for k, v in hardware.items() if v is not None))
    log.info(f"run directory {run_dir}: {HydraConfig.get().runtime.choices.get('objective')} on "
             f"{cfg.task.name} ({cfg.background.source} background), seed {cfg.seed}, {cfg.trainer.steps} env steps")
    trainer.set_seed(cfg.seed)
    # Handlers from here to the end: a second Ctrl-C during the final checkpoint or the teardown stops at once.
    with trainer.stop_on_signals():
        try:
            trainer.fit(agent, train_env, eval_env, replay, loggers, run_dir,
                        action_repeat=cfg.env.action_repeat, checkpoint=checkpoint)
        finally:
            loggers.close()
            train_env.close()
            eval_env.close()
    stopped = (f"stopped by a signal (continue with: {resume_command(run_dir)}); " if trainer.should_stop
               else "")
    message = (f"{stopped}run directory {run_dir} (env steps {trainer.env_step}, updates {trainer.update_step}, "
               f"episodes {trainer.episodes})")
    log.info(message)
    print(f"btrl: {message}")
    return run_dir


def _fail(error: BaseException) -> None:
    """One line on stderr and a non-zero exit; the traceback only with HYDRA_FULL_ERROR=1."""
    from btrl.trainer import NonFiniteError

    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise error
    print(f"btrl: error: {error}", file=sys.stderr)
    sys.exit(3 if isinstance(error, NonFiniteError) else 2)


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    from btrl.trainer import NonFiniteError

    try:
        run(cfg)
    except (ConfigError, NonFiniteError) as error:
        _fail(error)
    except MissingMandatoryValue as error:
        _fail(ConfigError(f"{error.full_key} is not set (give {error.full_key}=...)"))
    except KeyboardInterrupt:  # a second stop signal
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        run_dir = cfg.resume or HydraConfig.get().runtime.output_dir
        print(f"\nbtrl: stopped at once by a second signal; the last checkpoint in {run_dir}/checkpoints is "
              f"kept (continue with: {resume_command(Path(run_dir))})", file=sys.stderr)
        sys.exit(130)


def _override_key(text: str) -> str:
    """The key or group an override sets (`+a.b=1` -> `a.b`), or the text itself when it does not parse."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        return OverridesParser.create().parse_override(text).key_or_group
    except HydraException:
        return text


def with_saved_overrides(args: list[str]) -> list[str]:
    """`resume=<run>` alone continues the run as it was started: its saved overrides come first, then the
    ones given beside `resume=` replace those of the same key (and are checked as any resume is)."""
    if "-m" in args or "--multirun" in args:
        return args
    resume = [a.split("=", 1)[1] for a in args if a.startswith("resume=")]
    if not resume or resume[-1] in ("", "null"):
        return args
    saved_file = check_run_dir(resume[-1]) / ".hydra" / "overrides.yaml"
    saved = [str(o) for o in (OmegaConf.load(saved_file) if saved_file.is_file() else [])]
    given = {_override_key(a): a for a in args if not a.startswith("-")}
    merged, replaced = [], set()
    for text in saved:
        key = _override_key(text)
        if key == "resume" or key.split(".")[0].split("/")[0] == "hydra":
            continue  # the run directory is the resumed one; launcher settings are the sweep's
        if key in given:
            new = given[key]
            # `+key=v` added the key at the first start; `key=v` now sets the same key.
            merged.append("+" + new if text.startswith("+") and not new.startswith(("+", "~")) else new)
            replaced.add(key)
        else:
            merged.append(text)
    return merged + [a for a in args if a.startswith("-") or _override_key(a) not in replaced]


def with_suite_tasks(args: list[str]) -> list[str]:
    """`task=<domain_task>` without a preset in conf/task/ (e.g. task=finger_spin) means task.name=<it>."""
    if "-m" in args or "--multirun" in args:  # a sweep's task values go to the task group (check_overrides)
        return args
    from btrl.envs.dmc import resolve_task

    presets = config_groups().get("task", [])
    out = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if key == "task" and sep and value not in presets and re.fullmatch(r"[a-z0-9]+_[a-z0-9_]+", value):
            try:
                resolve_task(value)
            except ConfigError:
                pass  # not a suite task either: check_overrides names the presets and close matches
            else:
                arg = f"task.name={value}"
        out.append(arg)
    return out


def expand_args(args: list[str]) -> list[str]:
    """btrl-train's command line as Hydra gets it: a resume's saved overrides, suite tasks as task.name."""
    return with_suite_tasks(with_saved_overrides(args))


def precheck(args: list[str]) -> None:
    """Before Hydra makes a run directory: the command line composes, and (one run) its values are valid."""
    cfg = check_overrides(args)
    if cfg is None or "-m" in args or "--multirun" in args:
        return
    render_on_training_gpu(cfg.device)  # before validate imports dm_control
    validate(cfg)
    if cfg.resume:
        check_run_dir(cfg.resume)


def main() -> None:
    """Console script `btrl-train`."""
    try:
        args = expand_args(sys.argv[1:])
        precheck(args)
    except ConfigError as error:
        _fail(error)
    sys.argv[1:] = args
    _hydra_main()


if __name__ == "__main__":
    warnings.filterwarnings("default")
    main()
