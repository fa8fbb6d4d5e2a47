"""Load run directories (single runs, Hydra multiruns, folders of either) into one long DataFrame.

A run directory holds `metrics.jsonl` (one JSON object per logged step: `step`, `time`, namespaced tags),
`run.json` (objective, task, background, seed) and Hydra's `.hydra/{config,hydra,overrides}.yaml`.

`load_runs` returns the *long* format, one row per (run, step, tag), because that is what every plot
filters and groups by:

    run         str    the run directory
    objective   str    from run.json, else Hydra's choices, else the overrides ("unknown" if none)
    task        str    likewise
    background  str    likewise
    seed        Int64  from run.json, else .hydra/config.yaml, else the overrides (<NA> if none)
    overrides   str    the run's Hydra overrides, comma-joined ("" if none)
    config      str    "" when every run of its (objective, task, background) has the same config besides the
                       seed and incidental keys (INCIDENTAL_KEYS); else what tells this run's config apart,
                       e.g. "objective.lambd=0.1" or "experiment=cpu" — plots draw each config as its own curve
    <key>...           one column per override key other than objective/task/background/seed/hydra.*
                       (e.g. `objective.proj_dim`), numeric where every value parses as a number; a run
                       that did not override a key gets its value from its own `.hydra/config.yaml`.
                       Incidental keys (device, resume, callbacks, ...) and path values are left out
    step        int64  environment steps
    time        float  seconds since the run started
    tag         str    e.g. `eval/return`, `train/return`, `loss/model`
    value       float

`eval_returns(df)` narrows that to one row per (run, step) with a `return` column.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from btrl.errors import ConfigError

METRICS_FILE = "metrics.jsonl"
RUN_COLUMNS = ["run", "objective", "task", "background", "seed", "overrides", "config"]
# Keys (and their subkeys) that do not make a run a different experiment: where and how long it ran, what
# it logged. They never split curves and never become ablation columns.
INCIDENTAL_KEYS = ("seed", "device", "resume", "hydra", "callbacks", "logger", "trainer.steps",
                   "trainer.log_every", "trainer.max_nonfinite", "trainer.num_envs", "agent.compile",
                   "agent.compile_mode", "env.cache_mb", "replay.capacity_frames", "trainer.tf32",
                   "trainer.cudnn_benchmark")
MAX_LABEL_KEYS = 3  # a config label lists at most this many differing keys
VALUE_COLUMNS = ["step", "time", "tag", "value"]
_META_KEYS = ("objective", "task", "background", "seed")
_SKIP_DIRS = {".hydra", "episodes", "replay", "checkpoints", "tb", "tensorboard", "videos", "__pycache__", "wandb"}


# ------------------------------------------------------------------------------------------ finding runs
def find_run_dirs(path: str | Path) -> list[Path]:
    """Run directories (folders with a `metrics.jsonl`) at or below `path`, in natural order.

    A run's own subfolders (replay, checkpoints, ...) are not searched.
    """
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"no such file or directory: {path}")
    if path.is_file():
        path = path.parent if path.name == METRICS_FILE else path
        if not (path / METRICS_FILE).is_file():
            raise ConfigError(f"not a run directory or a folder of runs: {path}")
    found: list[Path] = []
    for root, dirs, files in os.walk(path):
        if METRICS_FILE in files:
            found.append(Path(root))
            dirs[:] = []  # a run directory is a leaf for our purposes
            continue
        dirs[:] = [d for d in dirs if d not in _SKIP_DIRS and not d.startswith(".")]
    return sorted(found, key=_natural_key)


def _natural_key(path: Path) -> tuple:
    # Hydra names multirun jobs 0, 1, ..., 10: sort them as numbers, not as strings.
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in path.parts)


_ROOT_MARKERS = ("setup.cfg", "pyproject.toml")


def project_root(start: str | Path | None = None) -> Path | None:
    """The nearest of `start` (default: the working directory) and its parents holding setup.cfg or pyproject.toml."""
    start = Path(start or Path.cwd()).resolve()
    return next((f for f in (start, *start.parents) if any((f / m).exists() for m in _ROOT_MARKERS)), None)


def find_results(path: str | Path | None = None, start: str | Path | None = None) -> Path:
    """The results folder to analyse: `path` if given, else the newest multirun under the nearest `multirun/`.

    A relative `path` is tried against `start` (default: the working directory), then against the project
    root — a Jupyter kernel starts in `notebooks/`, while `BTRL_RESULTS=multirun/...` was written from the
    root. The nearest `multirun/` is searched in `start` and its parents. Newest = the `multirun.yaml` written
    last; without any, the most recently modified folder that contains runs.
    """
    if path:
        path = Path(path).expanduser()
        tried = [path] if path.is_absolute() else [Path(start or Path.cwd()).resolve() / path]
        root = project_root(start)
        if not path.is_absolute() and root is not None and root / path not in tried:
            tried.append(root / path)
        for candidate in tried:
            if candidate.exists():
                return candidate
        raise ConfigError(f"results folder {str(path)!r} does not exist (tried {', '.join(map(str, tried))})")
    start = Path(start or Path.cwd()).resolve()
    for folder in (start, *start.parents):
        root = folder / "multirun"
        if root.is_dir():
            sweeps = [p.parent for p in root.glob("**/multirun.yaml")]
            if not sweeps:
                sweeps = sorted({r.parent for r in find_run_dirs(root)})
            if sweeps:
                return max(sweeps, key=lambda p: ((p / "multirun.yaml").stat().st_mtime
                                                  if (p / "multirun.yaml").exists() else p.stat().st_mtime))
            raise ConfigError(f"no runs under {root}")
    raise ConfigError(f"no multirun/ folder in {start} or its parents; set BTRL_RESULTS to a results folder")


def figures_dir(path: str | Path | None = None, start: str | Path | None = None) -> Path:
    """Folder for figures (created): `path` if given, else `figures/` at the project root.

    The project root is the nearest of `start` (default: the working directory) and its parents holding
    `multirun/`, `setup.cfg` or `pyproject.toml`; the working directory when there is none. A relative
    `path` is taken from the project root (as BTRL_RESULTS is), not from the kernel's `notebooks/`.
    """
    if path:
        folder = Path(path).expanduser()
        root = project_root(start)
        if not folder.is_absolute() and root is not None:
            folder = root / folder
    else:
        start = Path(start or Path.cwd()).resolve()
        markers = ("multirun", "setup.cfg", "pyproject.toml")
        root = next((f for f in (start, *start.parents) if any((f / m).exists() for m in markers)), start)
        folder = root / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


# ----------------------------------------------------------------------------------------- reading files
def read_metrics(path: str | Path) -> pd.DataFrame:
    """Read one `metrics.jsonl` into long format (step, time, tag, value).

    Unparseable lines (the truncated last line of a crashed run) are skipped with one warning; for a step
    logged more than once (a resumed run) the last occurrence of each (step, tag) wins.
    """
    path = Path(path)
    rows: list[tuple[int, float, str, float]] = []
    bad: list[int] = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                step = int(record["step"])
            except (ValueError, KeyError, TypeError):
                bad.append(number)
                continue
            if not isinstance(record, dict):
                bad.append(number)
                continue
            time_ = _as_float(record.get("time"))
            for tag, value in record.items():
                if tag in ("step", "time"):
                    continue
                value = _as_float(value)
                if value is not None:
                    rows.append((step, math.nan if time_ is None else time_, tag, value))
    if bad:
        warnings.warn(f"{path}: skipped {len(bad)} unreadable line(s) (line {', '.join(map(str, bad[:5]))}"
                      f"{', ...' if len(bad) > 5 else ''}); a crashed run's truncated last line is expected",
                      stacklevel=2)
    df = pd.DataFrame(rows, columns=VALUE_COLUMNS)
    df = df.astype({"step": "int64", "time": "float64", "value": "float64"})
    return df.drop_duplicates(["step", "tag"], keep="last").sort_values(["tag", "step"], kind="stable")


def _as_float(value: Any) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _read_yaml(path: Path) -> Any:
    if not path.is_file():
        return None
    try:
        return yaml.safe_load(path.read_text())
    except (yaml.YAMLError, OSError) as e:
        warnings.warn(f"cannot read {path}: {e}", stacklevel=3)
        return None


def parse_value(text: str) -> Any:
    """Parse an override value the way YAML would: `200` → 200, `1e-3` → 0.001, `true` → True, else str."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, str) and value.strip():
        try:
            return float(value)  # YAML 1.1 reads "1e-3" as a string
        except ValueError:
            return value
    return value if isinstance(value, (int, float, bool, str)) or value is None else text


def parse_overrides(overrides: Iterable[str]) -> dict[str, Any]:
    """`["objective=btrl", "+objective.weight=0.1"]` → `{"objective": "btrl", "objective.weight": 0.1}`."""
    parsed: dict[str, Any] = {}
    for item in overrides:
        key, sep, value = str(item).partition("=")
        key = key.lstrip("+~")
        if sep and key:
            parsed[key] = parse_value(value)
    return parsed


def _lookup(config: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(config, dict) or part not in config:
            return None
        config = config[part]
    return config if isinstance(config, (int, float, str, bool)) else None


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """Metadata of one run: objective, task, background, seed, overrides (list), overrides_dict, config."""
    run_dir = Path(run_dir)
    info: dict[str, Any] = {}
    run_json = run_dir / "run.json"
    if run_json.is_file():
        try:
            info = {k: v for k, v in json.loads(run_json.read_text()).items() if k in _META_KEYS}
        except (ValueError, OSError, AttributeError) as e:
            warnings.warn(f"cannot read {run_json}: {e}; falling back to .hydra/", stacklevel=2)
    hydra = _read_yaml(run_dir / ".hydra" / "hydra.yaml") or {}
    config = _read_yaml(run_dir / ".hydra" / "config.yaml") or {}
    overrides = _read_yaml(run_dir / ".hydra" / "overrides.yaml") or []
    if not isinstance(overrides, list):
        overrides = []
    parsed = parse_overrides(overrides)
    choices = _lookup_dict(hydra, "hydra.runtime.choices")
    for key in ("objective", "task", "background"):
        if info.get(key) is None:
            info[key] = choices.get(key, parsed.get(key))
        info[key] = "unknown" if info[key] is None else str(info[key])
    if info.get("seed") is None:
        info["seed"] = config.get("seed", parsed.get("seed")) if isinstance(config, dict) else parsed.get("seed")
    try:
        info["seed"] = None if info["seed"] is None else int(info["seed"])
    except (TypeError, ValueError):
        info["seed"] = None
    info["overrides"] = [str(o) for o in overrides if not str(o).lstrip("+~").startswith("hydra.")]
    info["overrides_dict"] = {k: v for k, v in parsed.items()
                              if k not in _META_KEYS and not is_incidental(k) and not _is_path(v)}
    info["config"] = config if isinstance(config, dict) else {}
    return info


def is_incidental(key: str) -> bool:
    """Whether a config key is one of INCIDENTAL_KEYS or below one (`callbacks.evaluate.every`)."""
    return any(key == k or key.startswith(k + ".") or key.startswith(k + "/") for k in INCIDENTAL_KEYS)


def _is_path(value: Any) -> bool:
    return isinstance(value, str) and ("/" in value or "\\" in value)


def _flatten(config: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(config, dict):
        return {prefix[:-1]: config} if prefix else {}
    flat: dict[str, Any] = {}
    for key, value in config.items():
        flat.update(_flatten(value, f"{prefix}{key}."))
    return flat


def config_labels(infos: list[dict[str, Any]]) -> list[str]:
    """One label per run: '' where its group (objective, task, background) has one config, else what differs.

    Configs are compared without the seed and INCIDENTAL_KEYS. The label lists the differing keys
    (`objective.lambd=0.1`), or, when more than MAX_LABEL_KEYS differ, the run's own overrides that not
    every run of the group shares (`experiment=cpu`; 'default config' if it has none).
    """
    flats = [{k: v for k, v in _flatten(info["config"]).items() if not is_incidental(k)} for info in infos]
    labels = [""] * len(infos)
    groups: dict[tuple, list[int]] = {}
    for i, info in enumerate(infos):
        groups.setdefault((info["objective"], info["task"], info["background"]), []).append(i)
    for members in groups.values():
        distinct = {repr(sorted(flats[i].items(), key=str)) for i in members}
        if len(distinct) < 2:
            continue
        keys = sorted({k for i in members for k in flats[i]
                       if len({repr(flats[j].get(k)) for j in members}) > 1})
        if len(keys) <= MAX_LABEL_KEYS:
            for i in members:
                labels[i] = ", ".join(f"{k}={_format(flats[i].get(k))}" for k in keys)
            continue
        overrides = [[o for o in infos[i]["overrides"] if o.split("=", 1)[0].lstrip("+~") not in _META_KEYS
                      and not is_incidental(o.split("=", 1)[0].lstrip("+~"))] for i in members]
        shared = set.intersection(*map(set, overrides))
        for i, own in zip(members, overrides):
            labels[i] = ", ".join(o for o in own if o not in shared) or "default config"
    return labels


def _format(value: Any) -> str:
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def _lookup_dict(config: Any, dotted: str) -> dict:
    for part in dotted.split("."):
        config = config.get(part) if isinstance(config, dict) else None
    return config if isinstance(config, dict) else {}


# -------------------------------------------------------------------------------------------- loading
def load_runs(paths: str | Path | Iterable[str | Path]) -> pd.DataFrame:
    """Load every run at or below `paths` (run dir, multirun folder, parent of several, or a list of these).

    Returns the long DataFrame described in the module docstring. Raises ConfigError when no run is found.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    run_dirs: list[Path] = []
    for path in paths:
        for run_dir in find_run_dirs(path):
            if run_dir not in run_dirs:
                run_dirs.append(run_dir)
    if not run_dirs:
        raise ConfigError(f"no runs (folders with {METRICS_FILE}) under {', '.join(map(str, paths))}")

    frames, infos = [], []
    for run_dir in run_dirs:
        metrics = read_metrics(run_dir / METRICS_FILE)
        if metrics.empty:
            warnings.warn(f"{run_dir}: no metrics logged yet, skipped", stacklevel=2)
            continue
        info = read_run_info(run_dir)
        infos.append(info)
        metrics.insert(0, "run", str(run_dir))
        frames.append(metrics)
    if not frames:
        raise ConfigError(f"runs under {', '.join(map(str, paths))} have no metrics yet")

    keys = sorted({k for info in infos for k in info["overrides_dict"]})
    meta = []
    for frame, info, label in zip(frames, infos, config_labels(infos)):
        row = {"run": frame["run"].iat[0], "objective": info["objective"], "task": info["task"],
               "background": info["background"], "seed": info["seed"],
               "overrides": ",".join(info["overrides"]), "config": label}
        for key in keys:
            value = info["overrides_dict"].get(key)
            row[key] = value if value is not None else _lookup(info["config"], key)
        meta.append(row)
    meta_df = pd.DataFrame(meta, columns=RUN_COLUMNS + keys)
    meta_df["seed"] = meta_df["seed"].astype("Int64")
    for key in keys:
        meta_df[key] = _maybe_numeric(meta_df[key])
    df = pd.concat(frames, ignore_index=True).merge(meta_df, on="run", how="left")
    return df[RUN_COLUMNS + keys + VALUE_COLUMNS]


def _maybe_numeric(column: pd.Series) -> pd.Series:
    values = column.dropna()
    if len(values) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return pd.to_numeric(column)
    return column.astype(object)


def override_keys(df: pd.DataFrame) -> list[str]:
    """The per-run override columns of a `load_runs` frame (e.g. `objective.proj_dim`)."""
    return [c for c in df.columns if c not in RUN_COLUMNS and c not in VALUE_COLUMNS and c != "return"]


def ablation_keys(df: pd.DataFrame) -> list[str]:
    """Override keys that take more than one value among the runs: the data's ablations."""
    per_run = df.drop_duplicates("run")
    return [k for k in override_keys(df) if per_run[k].dropna().nunique() > 1]


def ablation_runs(df: pd.DataFrame, key: str, others: str = "mode") -> pd.DataFrame:
    """Rows of the runs that have a value for `key`, the other ablation keys held fixed.

    `others="mode"` keeps, for every other key that varies, only runs at its most common value (a
    one-factor-at-a-time view when a folder holds several sweeps); `others="pool"` keeps every run.
    """
    if key not in df.columns:
        raise ConfigError(f"no override '{key}' in these runs (have: {', '.join(ablation_keys(df)) or 'none'})")
    if others not in ("mode", "pool"):
        raise ValueError(f"others must be 'mode' or 'pool', got {others!r}")
    df = df[df[key].notna()]
    if others == "mode":
        for other in ablation_keys(df):
            if other == key:
                continue
            per_run = df.drop_duplicates("run")[other].dropna()
            counts = per_run.value_counts()
            if len(counts) > 1:
                common = min(counts[counts == counts.max()].index, key=str)
                df = df[df[other].isna() | (df[other] == common)]
    return df


def runs_table(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its metadata and overrides, last step and number of logged steps."""
    cols = RUN_COLUMNS + override_keys(df)
    summary = df.groupby("run", sort=False).agg(last_step=("step", "max"), steps_logged=("step", "nunique"))
    return df.drop_duplicates("run")[cols].merge(summary, on="run").reset_index(drop=True)


def eval_returns(df: pd.DataFrame, tag: str = "eval/return") -> pd.DataFrame:
    """One row per (run, step) with the run's metadata and a `return` column (from `tag`)."""
    if "return" in df.columns and "tag" not in df.columns:
        return df  # already narrowed
    cols = RUN_COLUMNS + override_keys(df)
    out = df[df["tag"] == tag]
    return out[cols + ["step", "value"]].rename(columns={"value": "return"}).reset_index(drop=True)
