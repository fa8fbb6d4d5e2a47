"""Env throughput at 64 px, action repeat 2, random actions: clean, natural background, plain dm_control.

Rows: env/<task>/clean (agent frames/s; ratio to plain dm_control, goal >= 3), env/<task> (natural background;
ratio to clean, goal >= 0.8), env/<task>/dm_control_default (dm_control's default render quality, a new
`physics.render` per frame). The three are timed in turn within each repeat so load changes hit all alike.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import print_table, row, save_rows, time_repeats  # noqa: E402

from btrl.envs import TASKS, make_env, resolve_task  # noqa: E402

SIZE, ACTION_REPEAT = 64, 2


def _episode_runner(env, actions: np.ndarray):
    """A callable that runs len(actions) agent steps on a gymnasium env, resetting when an episode ends."""
    env.reset(seed=0)

    def run():
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
    return run


def _dm_control_runner(task: str, actions: np.ndarray):
    """The baseline: dm_control as shipped, default render quality, `physics.render` per agent step."""
    from dm_control import suite

    domain, name = resolve_task(task)
    env = suite.load(domain, name, task_kwargs={"random": 0})
    env.reset()

    def run():
        for action in actions:
            for _ in range(ACTION_REPEAT):
                time_step = env.step(action)
            env.physics.render(SIZE, SIZE, camera_id=0)
            if time_step.last():
                env.reset()
    return run


def run(tasks: tuple[str, ...] = TASKS, steps: int = 100, repeats: int = 3) -> list[dict]:
    """Frames/s rows (agent steps per second) for each task; see the module docstring."""
    rows = []
    for task in tasks:
        clean = make_env(task, background="none", size=SIZE, action_repeat=ACTION_REPEAT)
        natural = make_env(task, background="builtin", size=SIZE, action_repeat=ACTION_REPEAT)
        actions = np.random.default_rng(0).uniform(-1, 1, (steps,) + clean.action_space.shape)
        runners = {"clean": _episode_runner(clean, actions), "natural": _episode_runner(natural, actions),
                   "default": _dm_control_runner(task, actions)}
        for fn in runners.values():
            fn()  # warm-up: GL contexts, first video decoded
        rates = {k: [] for k in runners}
        for _ in range(repeats):
            for k, fn in runners.items():
                rates[k].extend(steps / t for t in time_repeats(fn, repeats=1, warmup=0))
        rows.append(row(f"env/{task}/clean", rates["clean"], "frames/s", f"env/{task}/dm_control_default",
                        rates["default"], higher_is_better=True))
        rows.append(row(f"env/{task}", rates["natural"], "frames/s", f"env/{task}/clean", rates["clean"],
                        higher_is_better=True))
        rows.append(row(f"env/{task}/dm_control_default", rates["default"], "frames/s",
                        higher_is_better=True))
        clean.close()
        natural.close()
    return rows


if __name__ == "__main__":
    results = run()
    print_table(results)
    save_rows(results)
