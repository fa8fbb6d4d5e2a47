"""Checks of a composed config that run before any environment starts, each failing in one line.

`check_overrides` composes the command line the way Hydra will and turns Hydra's errors for an unknown
group option or key into one line with close matches; `validate` checks values; `check_disk_space` the disk.
"""

from __future__ import annotations

import difflib
import importlib.util
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from btrl.errors import ConfigError, close_matches

CONF_DIR = Path(__file__).resolve().parent / "conf"

POSITIVE_INTS = [
    "env.size", "env.action_repeat", "env.episode_length",
    "model.cnn_depth", "model.deter", "model.stoch", "model.hidden", "model.reward_units",
    "model.reward_layers", "model.classes", "model.reward_bins", "behavior.horizon", "behavior.actor_units",
    "behavior.actor_layers",
    "behavior.critic_units", "behavior.critic_layers", "objective.proj_dim", "objective.proj_units",
    "objective.depth", "objective.dim", "objective.feat_units", "objective.embed_units", "objective.code_units",
    "trainer.steps", "trainer.train_every", "trainer.batch_size", "trainer.batch_length",
    "trainer.log_every", "trainer.max_nonfinite", "replay.capacity_frames", "behavior.bins",
]
NON_NEGATIVE_INTS = ["objective.proj_layers", "objective.warm_up", "trainer.prefill", "trainer.pretrain"]
NON_NEGATIVE = ["objective.weight", "objective.lambd", "objective.noise", "objective.consistency",
                "objective.iid_weight", "objective.center_weight", "model.free_nats", "model.kl_scale",
                "model.reward_scale", "agent.expl_noise", "behavior.actor_entropy", "behavior.slow_critic_reg",
                "behavior.actor_mean_reg"]
POSITIVE = ["objective.eps", "agent.model_lr", "agent.actor_lr", "agent.critic_lr", "agent.actor_lr_end",
            "agent.grad_clip", "agent.model_eps", "agent.actor_eps", "agent.critic_eps", "agent.model_clip",
            "agent.actor_clip", "agent.critic_clip",
            "trainer.train_ratio",
            "model.min_std", "behavior.init_std", "behavior.min_std", "behavior.mean_scale", "env.cache_mb",
            "behavior.max_std", "behavior.slow_critic_rate", "behavior.return_floor"]
UNIT_INTERVAL = ["model.unimix", "behavior.gamma", "behavior.lambda_", "behavior.slow_critic_rate",
                 "behavior.return_decay"]
# What makes a resumed run a different experiment: these must match the run being resumed.
MUST_MATCH_ON_RESUME = ["task", "background", "env.size", "env.action_repeat", "env.episode_length",
                        "env.camera", "model", "objective", "behavior", "seed"]
# Per stored frame besides the pixels: action (float32 × up to 12 dims), reward, two flags, npz overhead.
FRAME_OVERHEAD_BYTES = 64


def suggest(name: str, valid: list[str] | tuple[str, ...], n: int = 3) -> str:
    """' (did you mean: a, b?)' for `name`, ignoring case (objective=BTRL -> btrl), or '' when none is close."""
    same = [v for v in valid if v.lower() == name.lower()]
    by_lower = {v.lower(): v for v in valid}
    close = difflib.get_close_matches(name.lower(), list(by_lower), n=n, cutoff=0.6)
    matches = same or [by_lower[m] for m in close]
    return f" (did you mean: {', '.join(matches)}?)" if matches else ""


def _select(cfg: DictConfig, key: str) -> Any:
    return OmegaConf.select(cfg, key, default=None)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


_RULES: list[tuple[list[str], Callable[[Any], bool], str]] = [
    (POSITIVE_INTS, lambda v: _is_int(v) and v > 0, "a positive integer"),
    (NON_NEGATIVE_INTS, lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    (NON_NEGATIVE, lambda v: _is_number(v) and v >= 0, "a number >= 0"),
    (POSITIVE, lambda v: _is_number(v) and v > 0, "a positive number"),
    (UNIT_INTERVAL, lambda v: _is_number(v) and 0 <= v <= 1, "a number in [0, 1]"),
]


def validate(cfg: DictConfig) -> None:
    """Raise ConfigError for the first bad value, naming the key and what is valid."""
    if OmegaConf.is_missing(cfg.background, "source"):
        raise ConfigError("background.source is not set: background=path needs background.source=<folder of "
                          "videos or frame folders>")
    for keys, ok, what in _RULES:
        for key in keys:
            value = _select(cfg, key)
            if value is not None and not ok(value):
                raise ConfigError(f"{key} must be {what}, got {value!r}")
    if cfg.env.episode_length % cfg.env.action_repeat:
        raise ConfigError(f"env.episode_length ({cfg.env.episode_length}) must be a multiple of "
                          f"env.action_repeat ({cfg.env.action_repeat})")
    frames = cfg.env.episode_length // cfg.env.action_repeat + 1
    if cfg.trainer.batch_length > frames:
        raise ConfigError(f"trainer.batch_length ({cfg.trainer.batch_length}) is longer than an episode "
                          f"({frames} frames = env.episode_length / env.action_repeat + 1)")
    _check_schedule(cfg)
    _check_task_and_background(cfg)
    _check_loggers(cfg)
    _check_settings_fit_their_targets(cfg)


def _check_schedule(cfg: DictConfig) -> None:
    """Refuse a run that ends before its prefill does: it would collect random episodes and train nothing."""
    steps, prefill = cfg.trainer.steps, cfg.trainer.prefill
    if steps <= prefill:
        suggestion = steps // 5  # leaves most of the run for training
        raise ConfigError(f"trainer.steps ({steps}) is not more than trainer.prefill ({prefill}), so the run would "
                          f"only collect random episodes and train nothing; lower trainer.prefill "
                          f"(e.g. trainer.prefill={suggestion}) or raise trainer.steps above {prefill}")


# Hydra's own keys of a node, not arguments of its target.
_HYDRA_KEYS = {"_target_", "_partial_", "_recursive_", "_convert_", "_args_"}


def _check_settings_fit_their_targets(cfg: DictConfig) -> None:
    """Every key of a swappable part is an argument of its `_target_`: a setting of one option carried to
    another (behavior.actor_mean_reg with behavior=dreamer_v1) fails here in one line, not as a TypeError mid-build."""
    import inspect

    from hydra.utils import get_object

    for part in ("model", "objective", "behavior", "agent", "trainer"):
        node = _select(cfg, part)
        target = None if node is None else node.get("_target_")
        if target is None:
            continue
        try:
            params = inspect.signature(get_object(target)).parameters
        except (ImportError, AttributeError, ValueError, TypeError):
            continue  # an unimportable target is reported where it is built, with Hydra's own message
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            continue
        unknown = [k for k in node if k not in params and k not in _HYDRA_KEYS]
        if unknown:
            raise ConfigError(f"{part}.{unknown[0]} is not a setting of {target}: an experiment or override "
                              f"meant for another {part} option sets it")


def _check_loggers(cfg: DictConfig) -> None:
    for name, node in (_select(cfg, "logger") or {}).items():
        if node is not None and name == "wandb" and importlib.util.find_spec("wandb") is None:
            raise ConfigError("logger=wandb needs the wandb package: pip install 'btrl[wandb]'")


def _check_task_and_background(cfg: DictConfig) -> None:
    # The same checks make_env does, done here so bad input fails before the run directory is made.
    from btrl.envs.backgrounds import SPLITS, get_source
    from btrl.envs.dmc import resolve_task
    from btrl.envs.natural import MASKS

    resolve_task(str(cfg.task.name))
    source = str(cfg.background.source)
    masks = MASKS + ("none",) if source == "none" else MASKS
    if cfg.background.mask not in masks:
        raise ConfigError(f"unknown background.mask {cfg.background.mask!r}"
                          f"{close_matches(str(cfg.background.mask), masks)}; valid: {', '.join(masks)}")
    if source != "none":
        found = get_source(source)  # probes every video: missing, empty or unreadable folders fail here
        for split in SPLITS:
            found.videos(split)


def replay_bytes(steps: int, action_repeat: int, episode_length: int, size: int) -> int:
    """Disk bytes of the replay after `steps` env steps: every episode stays on disk (the RAM cache is bounded)."""
    agent_steps = steps // action_repeat
    episodes = -(-steps // episode_length)
    return (agent_steps + episodes) * (size * size * 3 + FRAME_OVERHEAD_BYTES)


def check_disk_space(cfg: DictConfig, run_dir: Path, disk_usage: Callable = shutil.disk_usage) -> None:
    """Refuse to start when the replay cannot fit on the disk of the run directory."""
    needed = replay_bytes(cfg.trainer.steps, cfg.env.action_repeat, cfg.env.episode_length, cfg.env.size)
    episodes = Path(run_dir) / "episodes"
    if episodes.is_dir():  # a resumed run: what is on disk already counts
        needed -= sum(p.stat().st_size for p in episodes.glob("*.npz"))
    probe = Path(run_dir).absolute()
    while not probe.exists():
        probe = probe.parent
    free = disk_usage(probe).free
    if free < needed:
        raise ConfigError(f"not enough disk space for the replay under {run_dir}: it needs about "
                          f"{needed / 2**30:.2f} GiB for trainer.steps={cfg.trainer.steps} (every episode is kept "
                          f"on disk), {free / 2**30:.2f} GiB free; lower trainer.steps or choose another "
                          "hydra.run.dir")


def check_run_dir(run_dir: str | Path) -> Path:
    """The directory `resume=` names, if it is a btrl run; ConfigError saying why not otherwise."""
    path = Path(run_dir).expanduser()
    if not path.is_dir():
        raise ConfigError(f"resume={run_dir}: no such directory")
    if not (path / ".hydra" / "config.yaml").is_file():
        raise ConfigError(f"resume={run_dir}: not a btrl run directory (no .hydra/config.yaml)")
    return path


def resume_differences(saved: DictConfig, current: DictConfig) -> list[str]:
    """Keys that matter and differ between a run's saved config and the one asked for now."""
    diffs = []
    for key in MUST_MATCH_ON_RESUME:
        old, new = _select(saved, key), _select(current, key)
        old = OmegaConf.to_container(old, resolve=True) if isinstance(old, DictConfig) else old
        new = OmegaConf.to_container(new, resolve=True) if isinstance(new, DictConfig) else new
        if old != new:
            diffs.append(_describe(key, old, new))
    return diffs


def _describe(key: str, old: Any, new: Any) -> str:
    if isinstance(old, dict) and isinstance(new, dict):
        parts = [f"{key}.{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new))
                 if old.get(k) != new.get(k)]
        return "; ".join(parts)
    return f"{key}: {old!r} -> {new!r}"


# ------------------------------------------------------------------------------------ command line
def config_groups(conf_dir: Path = CONF_DIR) -> dict[str, list[str]]:
    """Config group -> its options (yaml files), e.g. {'objective': ['btrl', 'cvrl', 'dreamer'], ...}."""
    return {d.name: sorted(p.stem for p in d.glob("*.yaml")) for d in sorted(conf_dir.iterdir())
            if d.is_dir() and d.name != "hydra"}


def _dotted_keys(node: Any, prefix: str = "") -> list[str]:
    if not isinstance(node, dict):
        return []
    keys = []
    for key, value in node.items():
        name = f"{prefix}{key}"
        keys += [name, *_dotted_keys(value, name + ".")]
    return keys


def _has_key(node: Any, key: str) -> bool:
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def check_overrides(args: list[str], conf_dir: Path = CONF_DIR) -> DictConfig | None:
    """Compose `args` (btrl-train's command line) as Hydra will; ConfigError with close matches if it fails.

    Returns the composed config (without the `hydra` node), or None when the command line holds flags
    other than -m/--multirun (Hydra's own options are left to Hydra).
    """
    if any(a.startswith("-") and a not in ("-m", "--multirun") for a in args):
        return None
    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    texts = [a for a in args if not a.startswith("-")]
    try:
        overrides = OverridesParser.create().parse_overrides(texts)
    except HydraException as error:
        raise ConfigError(f"cannot parse the command line: {_first_line(error)}") from None
    groups = config_groups(conf_dir)
    structural, plain, plain_keys = [], [], []  # group choices and +/~ edits; key=value; their keys
    for text, override in zip(texts, overrides):
        key = override.key_or_group
        if key.split(".")[0].split("/")[0] == "hydra":
            continue
        if key in groups and not override.is_delete():
            values = (list(override.sweep_string_iterator()) if override.is_sweep_override()
                      else [override.value()])
            for value in values:
                if isinstance(value, str) and value not in groups[key]:
                    hint = ("; any other dm_control task: task.name=<domain_task>, e.g. task.name=finger_spin"
                            if key == "task" else "")
                    raise ConfigError(f"unknown {key} {value!r}{suggest(value, groups[key])}; "
                                      f"valid: {', '.join(groups[key])}{hint}")
            structural.append(f"{key}={values[0]}" if override.is_sweep_override() else text)
        elif override.is_add() or override.is_force_add() or override.is_delete():
            structural.append(text)
        else:
            plain_keys.append(key)
            if not override.is_sweep_override():
                plain.append(text)

    def composed(overrides: list[str]) -> DictConfig:
        try:
            return compose(config_name="config", overrides=overrides)
        except HydraException as error:
            raise ConfigError(_first_line(error)) from None

    with initialize_config_dir(str(conf_dir), version_base="1.3", job_name="btrl_check"):
        # One composition when the command line is good (every btrl-train pays this before Hydra composes
        # again); the group choices alone only when it fails or a key is unknown, to name close matches.
        try:
            full = composed(structural + plain)
        except ConfigError:
            full = None
        tree = OmegaConf.to_container(full if full is not None else composed(structural), resolve=False)
        for key in plain_keys:
            if not _has_key(tree, key):
                valid = sorted(set(_dotted_keys(tree)))
                # A bare last part (steps=1000) means the keys that end in it (trainer.steps).
                ending = [k for k in valid if k.endswith("." + key)]
                hint = f" (did you mean: {', '.join(ending[:3])}?)" if ending else suggest(key, valid)
                raise ConfigError(f"unknown config key {key!r}{hint}; to add a new key write +{key}=...")
        return full if full is not None else composed(structural + plain)


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__
