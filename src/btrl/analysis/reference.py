"""Published evaluation returns, packaged as `published_returns.csv`, for overlaying on btrl's curves.

Columns: background, task, method, seed, env_step, eval_return, source. Two sources:

- Natural backgrounds ("natural (Kinetics driving_car, blue key)"): DreamerPro, DreamerV2 (fp32) and TPC
  (as reimplemented by DreamerPro's authors) on cartpole_swingup, cheetah_run, cup_catch, finger_spin,
  reacher_easy, walker_run; 3 seeds, each point the mean of 10 evaluation episodes. From the result file
  `plots/natural_background_dmc/runs.json` of github.com/fdeng18/dreamer-pro (Deng et al., "DreamerPro",
  ICML 2022). Their backgrounds are Kinetics "driving car" videos composited with a blue colour key, not the
  report's ILSVRC videos, so the comparison is indicative only.
- Clean DMC ("clean"): Dreamer v1 on cartpole_swingup, cheetah_run, cup_catch, hopper_hop,
  pendulum_swingup, walker_run; 5 seeds, one evaluation episode per point. From `scores/dreamer.json` of
  github.com/danijar/dreamer (Hafner et al., "Dream to Control", ICLR 2020); the authors note these scores
  came from an earlier hyperparameter setting.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

import pandas as pd

CLEAN = "clean"
_CLEAN_NAMES = {"clean", "none", "null", "off", "no", "plain"}


@lru_cache(maxsize=1)
def _table() -> pd.DataFrame:
    with resources.files("btrl.analysis").joinpath("published_returns.csv").open("rb") as f:
        df = pd.read_csv(f, dtype={"seed": str})
    return df


def load_reference(task: str | None = None, method: str | None = None,
                   background: str | None = None) -> pd.DataFrame:
    """Published returns, optionally filtered by task, method and background kind.

    `background`: None (all), "clean", "natural", or an exact value of the background column.
    """
    df = _table()
    if task is not None:
        df = df[df["task"] == task]
    if method is not None:
        df = df[df["method"] == method]
    if background is not None:
        if background == "natural":
            df = df[df["background"] != CLEAN]
        else:
            df = df[df["background"] == background]
    return df.reset_index(drop=True)


def reference_kind(background: str | None) -> str:
    """Which published setting matches a btrl background name: "clean" or "natural"."""
    return CLEAN if background is None or str(background).lower() in _CLEAN_NAMES else "natural"


def reference_curves(task: str | None = None, method: str | None = None,
                     background: str | None = None) -> pd.DataFrame:
    """Published mean return over seeds per (background, task, method, env_step), with the seed count `n`."""
    df = load_reference(task, method, background)
    return (df.groupby(["background", "task", "method", "env_step"], as_index=False)
              .agg(eval_return=("eval_return", "mean"), n=("seed", "nunique")))


def reference_summary() -> str:
    """One line naming, per background setting, the tasks that have published curves."""
    table = _table()
    parts = [f"{background}: {', '.join(sorted(group['task'].unique()))} (from {group['env_step'].min():,} "
             "env steps)" for background, group in table.groupby("background", sort=True)]
    return "; ".join(parts)
