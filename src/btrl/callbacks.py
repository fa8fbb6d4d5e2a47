"""Callbacks: what happens around the core loop (evaluation, checkpoints, videos, progress, collapse watch,
fault injection).

Hooks a callback may define, each called with the Trainer first:
on_fit_start, on_env_step, on_episode_end, on_before_backward(losses), on_log(metrics), on_fit_end.
"""

from __future__ import annotations

import io
import logging
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from btrl.errors import ConfigError

CHECKPOINT_NAME = "latest.pt"
PREVIOUS_NAME = "previous.pt"  # the checkpoint before latest.pt: the fallback when latest.pt is unreadable

log = logging.getLogger(__name__)


def _positive(name: str, value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ConfigError(f"callbacks.{name} must be a positive integer, got {value!r}")
    return value


def crossed(trainer: Any, every: int) -> bool:
    """True on the collection step that reaches a multiple of `every` (steps advance by action repeat × envs)."""
    return trainer.env_step % every < trainer.frames_per_step


class Evaluate:
    """Every `every` env steps (and at the end), `episodes` episodes on the eval videos with the eval policy.

    extra_policies: evaluation policies also played (as many episodes) and logged beside it, e.g. `[mean]` for a
    dreamer_v3 run that evaluates with `sample` (DreamerV3's protocol next to Dreamer v1's, from the same run).
    """

    def __init__(self, every: int = 10_000, episodes: int = 5, extra_policies: Sequence[str] = ()):
        self.every, self.episodes = _positive("evaluate.every", every), _positive("evaluate.episodes", episodes)
        self.extra_policies = list(extra_policies)
        self.last_step: int | None = None

    def on_fit_start(self, trainer: Any) -> None:
        from btrl.behavior.dreamer_v3 import check_evaluation_policy

        for policy in self.extra_policies:  # before the first update, not at the first evaluation
            check_evaluation_policy(trainer.agent.behavior, policy, "callbacks.evaluate.extra_policies")

    @staticmethod
    def owed_key(policy: str | None) -> str:
        """The name under which `trainer.owed` keeps an evaluation a stop signal cut off."""
        return "evaluate" if policy is None else f"evaluate:{policy}"

    def _run(self, trainer: Any, policies: Sequence[str | None] | None = None) -> None:
        """Play the run's evaluation policy (None), then the extra ones; the first episode's frames are kept
        (a few MB) for LogVideo to show. One cut off by a stop signal is owed, with those after it."""
        policies = [None, *self.extra_policies] if policies is None else list(policies)
        for i, policy in enumerate(policies):
            if trainer.evaluate(self.episodes, record=policy is None, policy=policy):
                trainer.owed.discard(self.owed_key(policy))
            else:  # abandoned: nothing was logged
                trainer.owed.update(self.owed_key(p) for p in policies[i:])
                break
        self.last_step = trainer.env_step

    def on_env_step(self, trainer: Any) -> None:
        if crossed(trainer, self.every) and trainer.env_step >= trainer.prefill:
            self._run(trainer)

    def on_resume(self, trainer: Any) -> None:
        owed = [p for p in [None, *self.extra_policies] if self.owed_key(p) in trainer.owed]
        if owed:
            log.info(f"env step {trainer.env_step}: the evaluation a stop signal cut off, again")
            self._run(trainer, owed)

    def on_fit_end(self, trainer: Any) -> None:
        # Not after a stop signal: a full evaluation took 25 s to minutes, and its row fell off the grid.
        if (self.last_step != trainer.env_step and trainer.update_step > 0 and not trainer.crashed
                and not trainer.should_stop):
            self._run(trainer)


class Checkpoint:
    """Every `every` env steps and at the end: models, optimizers, counters, RNG states, written atomically.

    The one before is kept as previous.pt, so a latest.pt damaged after it was written still leaves a start.
    """

    def __init__(self, every: int = 10_000):
        self.every = _positive("checkpoint.every", every)
        self.last_step: int | None = None

    @staticmethod
    def path(run_dir: str | Path, name: str = CHECKPOINT_NAME) -> Path:
        return Path(run_dir) / "checkpoints" / name

    def save(self, trainer: Any) -> Path:
        from btrl.utils.io import atomic_write_bytes

        buffer = io.BytesIO()
        torch.save(trainer.state_dict(), buffer)
        path = self.path(trainer.run_dir)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            _keep_as_previous(path)
        atomic_write_bytes(path, buffer.getvalue())
        trainer.loggers.flush()
        self.last_step = trainer.env_step
        log.info(f"env step {trainer.env_step}: checkpoint {path} (updates {getattr(trainer, 'update_step', '?')})")
        return path

    def on_env_step(self, trainer: Any) -> None:
        if crossed(trainer, self.every):
            self.save(trainer)

    def on_fit_end(self, trainer: Any) -> None:
        # After a numerical fault the last good checkpoint must survive untouched. A stop that cut off work
        # after this step's checkpoint (a probe after it) saves again, so that the resumed run owes it.
        if not trainer.crashed and (self.last_step != trainer.env_step or trainer.owed):
            self.save(trainer)


def _keep_as_previous(path: Path) -> None:
    # A hard link under a temporary name, then an atomic rename: latest.pt stays in place all along.
    from btrl.utils.io import atomic_write_bytes, is_temporary

    previous = path.with_name(PREVIOUS_NAME)
    tmp = path.with_name(f".{PREVIOUS_NAME}.{os.getpid()}.link.tmp")
    assert is_temporary(tmp)
    try:
        if tmp.exists():
            tmp.unlink()
        os.link(path, tmp)
        os.replace(tmp, previous)
    except OSError:  # no hard links on this file system: copy
        atomic_write_bytes(previous, path.read_bytes())


def _read_checkpoint(path: Path) -> dict:
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or not {"agent", "optimizers", "counters", "rng"} <= set(state):
        raise ValueError("not a btrl checkpoint (keys agent, optimizers, counters, rng missing)")
    return state


def load_checkpoint(run_dir: str | Path) -> dict | None:
    """latest.pt, else previous.pt when latest is unreadable (with a warning naming it), else None."""
    for name in (CHECKPOINT_NAME, PREVIOUS_NAME):
        path = Checkpoint.path(run_dir, name)
        if not path.exists():
            continue
        try:
            state = _read_checkpoint(path)
        except Exception as error:  # a truncated or corrupt file: try the one before
            warnings.warn(f"checkpoint {path} is unreadable ({type(error).__name__}: {error}); ignoring it",
                          stacklevel=2)
            continue
        if name != CHECKPOINT_NAME:
            warnings.warn(f"resuming from {path} (env step {state['counters']['env_step']})", stacklevel=2)
        return state
    return None


class LogVideo:
    """Every `every` env steps: the evaluation episode and, for decoders, the open-loop prediction."""

    def __init__(self, every: int = 50_000, fps: int = 20, context: int = 5, samples: int = 4,
                 length: int = 50):
        self.every, self.fps = _positive("log_video.every", every), _positive("log_video.fps", fps)
        # Frames per open-loop video (Dreamer's: 5 context + 45 imagined), independent of the training windows:
        # short training windows (8 frames, say) would leave 3 imagined frames to look at.
        self.context, self.samples = context, samples
        self.length = max(_positive("log_video.length", length), context + 1)
        self.last_step: int | None = None

    def on_env_step(self, trainer: Any) -> None:
        if crossed(trainer, self.every) and trainer.update_step > 0:
            self.log(trainer)

    def on_fit_end(self, trainer: Any) -> None:
        if (trainer.update_step > 0 and not trainer.crashed and not trainer.should_stop
                and self.last_step != trainer.env_step):
            self.log(trainer)

    def log(self, trainer: Any) -> None:
        from btrl.loggers import write_mp4

        self.last_step = trainer.env_step
        if trainer.last_eval_frames is not None:
            trainer.loggers.log_video("eval/episode", trainer.last_eval_frames, trainer.env_step, self.fps)
            # Also a file any player opens: <run>/videos/eval_<env step>.mp4.
            write_mp4(trainer.run_dir / "videos" / f"eval_{trainer.env_step}.mp4", trainer.last_eval_frames,
                      self.fps)
            trainer.last_eval_frames = None
        # Shorter episodes than `length`: the training windows, which the replay is known to hold.
        length = self.length if trainer.replay.has_sequences(self.length) else trainer.batch_length
        if not trainer.replay.has_sequences(length):
            return
        batch = trainer._batch_to_device(trainer.replay.sample(self.samples, length))
        with torch.no_grad():
            video = trainer.agent.world_model.open_loop_prediction(batch, context=self.context)
        if video is not None:  # (N, T, 3, H, 3W) in [0, 1]: truth | model | error
            frames = (video.float().clamp(0, 1) * 255).to(torch.uint8)
            frames = torch.cat(list(frames), dim=-2)  # samples stacked vertically: (T, 3, N·H, 3W)
            trainer.loggers.log_video("world_model/open_loop", frames.permute(0, 2, 3, 1).cpu().numpy(),
                                      trainer.env_step, self.fps)


def remaining_seconds(env_left: int, updates_left: int, step_seconds: float, steps_timed: int,
                      update_seconds: float, updates_timed: int) -> float | None:
    """Seconds a run still needs: env steps left at the measured cost of a step (collection, evaluations,
    checkpoints) plus updates left at the measured cost of an update.

    None while a cost that is still owed has not been measured: before the first update, the prefill's random
    steps say nothing of what an update costs (a 50k run showed `ETA 1 min` with 30 min left).
    """
    if (env_left > 0 and steps_timed <= 0) or (updates_left > 0 and updates_timed <= 0):
        return None
    step_cost = step_seconds / steps_timed if steps_timed > 0 else 0.0
    update_cost = update_seconds / updates_timed if updates_timed > 0 else 0.0
    return max(env_left, 0) * step_cost + max(updates_left, 0) * update_cost


def format_eta(seconds: float | None) -> str:
    """'not known yet', '<1 min', '12 min' or '2 h 05 min'."""
    if seconds is None or seconds != seconds:  # None or NaN
        return "not known yet"
    minutes = round(seconds / 60)
    if seconds < 30:
        return "<1 min"
    return f"{minutes} min" if minutes < 60 else f"{minutes // 60} h {minutes % 60:02d} min"


class ProgressBar:
    """tqdm over env steps with fps, last returns and ETA; the same as a line in the run's log every `log_every`.

    The ETA counts the updates still owed (`trainer.total_updates`) at their measured cost, and the env steps
    left at the cost of a step since training began (policy steps, evaluations); before the first update of
    this fit it says `not known yet`. tqdm's own remaining time, from the env-step rate alone, is not shown.

    In a multirun the bar carries the trainer's label (`job 3: btrl cheetah_run s1`), so the jobs that a
    parallel launcher runs at once can be told apart, and each job's log (`<job>/train.log`) has its progress.
    """

    BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]"

    def __init__(self, refresh_every: int = 100, log_every: float = 0.1):
        self.refresh_every = refresh_every
        if not 0 < log_every <= 1:
            raise ConfigError(f"callbacks.progress.log_every must be a fraction in (0, 1], got {log_every!r}")
        self.log_every = log_every  # of trainer.steps, between progress lines in the log
        self.bar = None
        self.clock = time.perf_counter  # replaceable, so a test can set the times

    def on_fit_start(self, trainer: Any) -> None:
        from tqdm.auto import tqdm

        label = getattr(trainer, "label", None)
        self.bar = tqdm(total=trainer.steps, initial=trainer.env_step, unit="step", dynamic_ncols=True,
                        desc=f"{label}: env steps" if label else "env steps", bar_format=self.BAR_FORMAT,
                        disable=os.environ.get("BTRL_NO_PROGRESS") == "1")
        self.shown = trainer.env_step
        self.logged = trainer.env_step
        # (clock, env step, update step, seconds in updates) at this fit's start, and after its first burst.
        self._fit_start = (self.clock(), trainer.env_step, trainer.update_step, 0.0)
        self._training_start: tuple[float, int, int, float] | None = None
        log.info(f"{label + ': ' if label else ''}env step {trainer.env_step} of {trainer.steps}: "
                 f"{'resuming' if trainer.env_step else 'starting'}")

    def eta(self, trainer: Any) -> float | None:
        """Seconds left (see `remaining_seconds`), or None while not known."""
        now, spent = self.clock(), getattr(trainer, "update_seconds", 0.0)
        start_time, start_step, start_update, _ = self._fit_start
        if self._training_start is None and trainer.update_step > start_update:
            self._training_start = (now, trainer.env_step, trainer.update_step, spent)
        # A step's cost since training began (policy actions and evaluations cost more than random ones);
        # the whole fit's until a step has followed the first burst.
        since = self._training_start
        if since is None or trainer.env_step <= since[1]:
            since = (start_time, start_step, start_update, 0.0)
        step_seconds = max(now - since[0] - (spent - since[3]), 0.0)
        updates_left = max(getattr(trainer, "total_updates", 0) - trainer.update_step, 0)
        return remaining_seconds(trainer.steps - trainer.env_step, updates_left, step_seconds,
                                 trainer.env_step - since[1], spent, trainer.update_step - start_update)

    def _postfix(self, trainer: Any) -> dict[str, Any]:
        postfix = {"fps": f"{trainer.fps:.0f}", "updates": trainer.update_step}
        if trainer.last_train_return is not None:
            postfix["return"] = f"{trainer.last_train_return:.1f}"
        if trainer.last_eval_return is not None:
            postfix["eval"] = f"{trainer.last_eval_return:.1f}"
        return postfix

    def on_env_step(self, trainer: Any) -> None:
        done = trainer.env_step >= trainer.steps
        refresh = trainer.env_step - self.shown >= self.refresh_every or done
        log_now = trainer.env_step - self.logged >= self.log_every * trainer.steps or done
        if not (refresh or log_now):
            return
        eta = format_eta(self.eta(trainer))
        if refresh:
            self.bar.update(trainer.env_step - self.shown)
            self.shown = trainer.env_step
            self.bar.set_postfix({**self._postfix(trainer), "ETA": eta}, refresh=False)
        if log_now:
            self.logged = trainer.env_step
            fields = ", ".join(f"{k} {v}" for k, v in self._postfix(trainer).items())
            log.info(f"env step {trainer.env_step}/{trainer.steps} ({trainer.env_step / trainer.steps:.0%}): "
                     f"{fields}, ETA {eta}")

    def on_fit_end(self, trainer: Any) -> None:
        if self.bar is not None:
            self.bar.close()


class CollapseWatch:
    """Warns once per representation when the logged diagnostics show complete collapse.

    Collapse: effective rank at most `max_rank` (a constant representation has effective rank exactly 1).
    The diagnostics (`diagnostics/<name>/effective_rank`) are computed by the world model at log steps.
    """

    def __init__(self, max_rank: float = 1.1, names: tuple[str, ...] = ("feat", "embed")):
        if not max_rank >= 1:
            raise ConfigError(f"callbacks.collapse_watch.max_rank must be >= 1, got {max_rank!r}")
        self.max_rank, self.names = float(max_rank), tuple(names)
        self.warned: dict[str, int] = {}  # name -> env step of the warning

    def on_log(self, trainer: Any, metrics: dict) -> None:
        for name in self.names:
            rank = metrics.get(f"diagnostics/{name}/effective_rank")
            if name in self.warned or rank is None or not rank <= self.max_rank:  # NaN is not collapse
                continue
            self.warned[name] = trainer.env_step
            dead = metrics.get(f"diagnostics/{name}/dead_dims")
            dead_text = "" if dead is None else f", {dead:.0f} dead dimensions"
            log.warning(f"representation collapse: diagnostics/{name}/effective_rank = {rank:.3f}{dead_text} "
                        f"at env step {trainer.env_step} (update {trainer.update_step}); the {name} is "
                        "(nearly) constant across the batch")


class InjectNonFinite:
    """Fault injection for tests and drills: makes the model loss NaN on the given update numbers."""

    def __init__(self, updates: list[int] | None = None, every_from: int | None = None):
        self.updates = set(updates or [])
        self.every_from = every_from

    def on_before_backward(self, trainer: Any, losses: dict) -> None:
        step = trainer.update_step
        if step in self.updates or (self.every_from is not None and step >= self.every_from):
            losses["model"] = losses["model"] * float("nan")
