"""The training loop and its schedules — the only place that calls backward, clips and steps optimizers.

Lightning-style: the agent computes losses (`training_step`) and names its optimizers
(`configure_optimizers`); evaluation, checkpoints, videos and the progress bar are callbacks.
All schedules count environment frames (action repeat included), as papers report them.
"""

from __future__ import annotations

import contextlib
import logging
import math
import random
import signal
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from btrl.errors import ConfigError
from btrl.precision import resolve_precision

log = logging.getLogger(__name__)


class NonFiniteError(RuntimeError):
    """Raised after too many consecutive updates with a non-finite loss or gradient."""


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and every GPU)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def resolve_device(device: str) -> torch.device:
    """'auto' picks CUDA when present, else CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class Trainer:
    """Collects experience, updates the agent on replayed sequences, and drives the callbacks."""

    def __init__(self, steps: int = 500_000, prefill: int = 5000, train_every: int = 1000,
                 train_ratio: float = 0.1, pretrain: int = 0, batch_size: int = 50, batch_length: int = 50,
                 behavior_updates: int = 1, log_every: int = 100, precision: str = "32", max_nonfinite: int = 10,
                 num_envs: int = 1, device: str = "auto", callbacks: Iterable[Any] = (), label: str | None = None):
        for name, value in {"steps": steps, "train_every": train_every, "batch_size": batch_size,
                            "batch_length": batch_length, "behavior_updates": behavior_updates,
                            "log_every": log_every,
                            "max_nonfinite": max_nonfinite, "num_envs": num_envs}.items():
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ConfigError(f"trainer.{name} must be a positive integer, got {value!r}")
        for name, value in {"prefill": prefill, "pretrain": pretrain}.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"trainer.{name} must be a non-negative integer, got {value!r}")
        if not train_ratio > 0:
            raise ConfigError(f"trainer.train_ratio must be positive, got {train_ratio!r}")
        self.steps, self.prefill, self.train_every, self.train_ratio = steps, prefill, train_every, train_ratio
        self.pretrain = pretrain
        self.batch_size, self.batch_length, self.log_every = batch_size, batch_length, log_every
        self.behavior_updates = behavior_updates  # actor-critic updates per world-model update
        self.max_nonfinite, self.num_envs = max_nonfinite, num_envs
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)  # "32" or "bf16"
        self.callbacks = list(callbacks)
        self.label = label  # e.g. "job 3: btrl cheetah_run s1" in a multirun: names the progress bar
        # Counters saved in checkpoints.
        self.env_step = 0
        self.update_step = 0
        self.episodes = 0
        self.skipped_updates = 0
        self.nonfinite_streak = 0
        # Step-scheduled work a stop signal cut off at env_step ('evaluate', 'probe', ...): saved with the
        # checkpoint, so the resumed run does it first (on_resume) and its row is not missing from the curves.
        self.owed: set[str] = set()
        # Run-time state that callbacks read.
        self.should_stop = False
        self.crashed = False
        self.last_train_return: float | None = None
        self.last_eval_return: float | None = None
        self.last_eval_frames: np.ndarray | None = None
        self.fps = 0.0  # env steps per second since this fit started (a resume starts a new count)
        self._seed = 0
        self._handling_signals = False

    # ----------------------------------------------------------------------------------- the loop
    def fit(self, agent: torch.nn.Module, train_envs: Any, eval_env: Any, replay: Any, loggers: Any,
            run_dir: str | Path, action_repeat: int, checkpoint: dict | None = None) -> None:
        """Train until `steps` env steps, a stop signal, or a fault; callbacks see every phase.

        train_envs: a gymnasium vector env (`btrl.collect.vector_env`; one env runs in this process).
        """
        from btrl.collect import Collector

        self.agent, self.eval_env = agent.to(self.device), eval_env
        self.replay, self.loggers, self.run_dir = replay, loggers, Path(run_dir)
        self.action_repeat = action_repeat
        # Env frames per collection step: schedules test "crossed a multiple of N" against this.
        self.frames_per_step = action_repeat * train_envs.num_envs
        self.collector = Collector(train_envs, self.agent, self.device, seed=self._seed)
        self.optimizers = agent.configure_optimizers()
        if checkpoint is not None:
            self.load_state_dict(checkpoint)
        self._call("on_fit_start")
        self._fps_clock = self._fit_clock = (time.perf_counter(), self.env_step)
        self.crashed = False
        # The handlers stay installed through on_fit_end, so a second signal stops at once wherever it comes.
        with self.stop_on_signals():
            try:
                if checkpoint is not None:
                    self._call("on_resume")
                    if not self.should_stop:  # what no callback took up (one since dropped) is not owed on
                        self.owed.clear()
                while self.env_step < self.steps and not self.should_stop:
                    self._collect_step(random_action=self.env_step < self.prefill)
                    if self._updates_due_now():
                        self._train_burst()
                    self._call("on_env_step")
            except BaseException:
                self.crashed = True  # callbacks must not overwrite the last good checkpoint
                raise
            finally:
                self._call("on_fit_end")
                self.loggers.flush()

    def _updates_due_now(self) -> bool:
        """Bursts of updates every `train_every` env steps, the first right after prefill."""
        if self.env_step < self.prefill or not self.replay.has_sequences(self.batch_length):
            return False
        return self.env_step % self.train_every < self.frames_per_step or self.update_step == 0

    def _updates_owed(self, env_step: int) -> int:
        """Updates owed by `env_step`: train_ratio per env step since prefill, plus one burst to start with and
        `pretrain` more (DreamerV2's pretraining on the prefill data, before the policy collects), so a resumed
        run owes exactly what it would have."""
        return math.floor(self.train_ratio * (env_step - self.prefill + self.train_every)) + self.pretrain

    @property
    def total_updates(self) -> int:
        """The updates a whole run makes: what is owed at the last env step."""
        return self._updates_owed(self.steps)

    def _anneal_learning_rates(self) -> None:
        """Each optimizer with an `lr_end`: linear from `lr` at update 0 to `lr_end` at the run's last update.

        A function of `update_step` alone, so a resumed run continues the same line.
        """
        progress = min(1.0, self.update_step / max(1, self.total_updates - 1))
        for spec in self.optimizers.values():
            if spec.lr_end is not None:
                for group in spec.optimizer.param_groups:
                    group["lr"] = spec.lr + (spec.lr_end - spec.lr) * progress

    def _train_burst(self) -> None:
        for _ in range(max(0, self._updates_owed(self.env_step) - self.update_step)):
            self.update()
            if self.should_stop:
                return

    # ------------------------------------------------------------------------------- collection
    def set_seed(self, seed: int) -> None:
        """Seed python, numpy, torch, random actions and the environments' first reset."""
        seed_everything(seed)
        self._seed = seed

    def _collect_step(self, random_action: bool) -> None:
        """One step of every training env (uniform random actions during prefill)."""
        finished = self.collector.step(random_action=random_action)
        self.env_step += self.frames_per_step
        start_time, start_step = self._fit_clock
        self.fps = (self.env_step - start_step) / max(time.perf_counter() - start_time, 1e-9)
        for episode in finished:
            self._finish_episode(episode)

    def _finish_episode(self, episode: dict[str, np.ndarray]) -> None:
        self.replay.add_episode(episode)
        self.episodes += 1
        self.last_train_return = float(episode["reward"].sum())
        now = time.perf_counter()
        start_time, start_step = self._fps_clock
        episode_fps = (self.env_step - start_step) / max(now - start_time, 1e-9)  # updates included
        self._fps_clock = (now, self.env_step)
        self.loggers.log_scalars({"train/return": self.last_train_return,
                                  "train/length": len(episode["reward"]) - 1,
                                  "train/episodes": self.episodes, "env/fps": episode_fps,
                                  "replay/frames": self.replay.num_frames}, self.env_step)
        self._call("on_episode_end")

    # ---------------------------------------------------------------------------------- updates
    def _batch_to_device(self, batch: dict[str, np.ndarray]) -> dict[str, Tensor]:
        # Images travel as uint8 (4× less than float); the world model scales them on the device.
        return {k: torch.as_tensor(v).to(self.device, non_blocking=True) for k, v in batch.items()}

    def update(self) -> dict[str, Tensor]:
        """One update of every optimizer on a fresh batch, then `behavior_updates - 1` more of the actor and
        critic from the same batch's posterior states. Anything non-finite skips the rest of the update (the
        consecutive-skip count is of updates, not of optimizer steps)."""
        log_now = (self.update_step + 1) % self.log_every == 0
        self._anneal_learning_rates()
        batch = self._batch_to_device(self.replay.sample(self.batch_size, self.batch_length))
        with self._autocast():
            losses, metrics = self.agent.training_step(batch, diagnostics=log_now)
        self._call("on_before_backward", losses=losses)
        norms, finite = self._step(losses)
        for _ in range(self.behavior_updates - 1):
            if not finite:
                break
            with self._autocast():
                losses, behavior_metrics = self.agent.behavior_step()
            step_norms, finite = self._step(losses)
            norms.update(step_norms)
            metrics.update(behavior_metrics)  # the last behaviour update's, as logged for one update
        if finite:
            self.nonfinite_streak = 0
        else:
            self._skip_update(losses, norms)
        self.update_step += 1
        metrics.update({f"grad_norm/{name}": norm.detach() for name, norm in norms.items()})
        if log_now:
            self._log_update(metrics)
        return metrics

    def _autocast(self) -> contextlib.AbstractContextManager:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def _step(self, losses: dict[str, Tensor]) -> tuple[dict[str, Tensor], bool]:
        """Backward and clip for the optimizers named in `losses`, and their step if every loss and gradient
        norm is finite; returns the norms and whether it stepped."""
        specs = {name: self.optimizers[name] for name in losses}
        for spec in specs.values():
            spec.optimizer.zero_grad(set_to_none=True)
        # One backward for all: each loss's graph reaches only its own optimizer's parameters
        # (the behaviour learner freezes the world model and critic while it imagines).
        torch.stack([loss.float() for loss in losses.values()]).sum().backward()
        norms = {name: torch.nn.utils.clip_grad_norm_(spec.params, spec.clip) for name, spec in specs.items()}
        health = torch.stack([*(loss.detach().float() for loss in losses.values()), *norms.values()])
        finite = bool(torch.isfinite(health).all())  # the one host sync of an optimizer step
        if finite:
            for spec in specs.values():
                spec.optimizer.step()
        return norms, finite

    def _skip_update(self, losses: dict[str, Tensor], norms: dict[str, Tensor]) -> None:
        for spec in self.optimizers.values():
            spec.optimizer.zero_grad(set_to_none=True)
        self.skipped_updates += 1
        self.nonfinite_streak += 1
        bad = [f"loss/{k}" for k, v in losses.items() if not torch.isfinite(v).all()]
        bad += [f"grad_norm/{k}" for k, v in norms.items() if not torch.isfinite(v).all()]
        self.loggers.log_scalars({"train/skipped_updates": self.skipped_updates}, self.env_step)
        if self.nonfinite_streak >= self.max_nonfinite:
            raise NonFiniteError(
                f"{self.nonfinite_streak} updates in a row had non-finite values in {', '.join(bad)} "
                f"(at env step {self.env_step}, update {self.update_step}); the last good checkpoint "
                f"is kept in {self.run_dir / 'checkpoints'}")

    def _log_update(self, metrics: dict[str, Tensor]) -> None:
        scalars = {k: v for k, v in metrics.items() if not k.startswith("image/")}
        values = torch.stack([v.detach().float().reshape(()) for v in scalars.values()]).cpu().tolist()
        logged = dict(zip(scalars, values))
        logged.update({"train/updates": self.update_step, "train/skipped_updates": self.skipped_updates})
        logged.update({f"train/lr_{name}": spec.optimizer.param_groups[0]["lr"]
                       for name, spec in self.optimizers.items() if spec.lr_end is not None})
        self.loggers.log_scalars(logged, self.env_step)
        for key, image in metrics.items():
            if key.startswith("image/"):
                img = (image.detach().float().clamp(0, 1) * 255).to(torch.uint8)  # (C, H, W)
                img = img.expand(3, *img.shape[1:]) if img.shape[0] == 1 else img
                self.loggers.log_image(key[len("image/"):], img.permute(1, 2, 0).cpu().numpy(), self.env_step)
        self._call("on_log", metrics=logged)

    # ------------------------------------------------------------------------------- evaluation
    @torch.no_grad()
    def evaluate(self, episodes: int, record: bool = False, policy: str | None = None) -> dict[str, float]:
        """Returns of `episodes` episodes on the eval videos with the behaviour's eval policy; frames of the first.

        policy: play this evaluation policy instead (`mean` or `sample`, behaviours with an `eval_policy`),
        logged as `eval/return_<policy>_policy`, beside the run's own `eval/return`.
        A stop signal abandons the evaluation at once: nothing is logged (a partial evaluation is no row).
        """
        from btrl.behavior.dreamer_v3 import evaluating_with
        from btrl.evaluate import play_episode

        returns, frames = [], None
        with evaluating_with(self.agent.behavior, policy, "an evaluation's policy"):
            for i in range(episodes):
                played = play_episode(self.agent, self.eval_env, self.device, record=record and i == 0,
                                      should_stop=lambda: self.should_stop)
                if played is None:
                    log.info(f"env step {self.env_step}: evaluation abandoned by the stop signal")
                    return {}
                returns.append(played[0])
                frames = played[1] if i == 0 else frames
        key = "eval/return" if policy is None else f"eval/return_{policy}_policy"
        result = {key: float(np.mean(returns)), f"{key}_std": float(np.std(returns))}
        if policy is None:  # the run's own evaluation: what the progress bar and LogVideo show
            self.last_eval_return, self.last_eval_frames = result[key], frames
            result["eval/episodes"] = float(episodes)
        self.loggers.log_scalars(result, self.env_step)
        log.info(f"env step {self.env_step}: eval {key[5:].replace('_', ' ')} {result[key]:.1f} ± "
                 f"{np.std(returns):.1f} ({episodes} episodes)")
        return result

    # ------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Everything a resumed run needs, besides the replay (which lives on disk)."""
        return {
            "agent": self.agent.state_dict(),
            "optimizers": {k: s.optimizer.state_dict() for k, s in self.optimizers.items()},
            "counters": {"env_step": self.env_step, "update_step": self.update_step, "episodes": self.episodes,
                         "skipped_updates": self.skipped_updates, "owed": sorted(self.owed)},
            "rng": {"python": random.getstate(), "numpy": np.random.get_state(),
                    "torch": torch.get_rng_state(), "action": self.collector.rng.bit_generator.state,
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                    "noise": None if self.collector.noise is None else self.collector.noise.state_dict()},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict()`."""
        self.agent.load_state_dict(state["agent"])
        for name, spec in self.optimizers.items():
            spec.optimizer.load_state_dict(state["optimizers"][name])
        counters = state["counters"]
        self.env_step, self.update_step = counters["env_step"], counters["update_step"]
        self.episodes, self.skipped_updates = counters["episodes"], counters["skipped_updates"]
        self.owed = set(counters.get("owed", ()))  # checkpoints before it owe nothing
        rng = state["rng"]
        random.setstate(rng["python"])
        np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])
        self.collector.rng.bit_generator.state = rng["action"]
        if rng.get("noise") is not None and self.collector.noise is not None:
            self.collector.noise.load_state_dict(rng["noise"])
        if rng.get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])

    # ---------------------------------------------------------------------------------- plumbing
    def _call(self, hook: str, **kwargs: Any) -> None:
        for callback in self.callbacks:
            method = getattr(callback, hook, None)
            if method is not None:
                method(self, **kwargs)

    @contextlib.contextmanager
    def stop_on_signals(self):
        """SIGINT/SIGTERM: stop after the current step (or update) with a final checkpoint; a second: at once.

        Re-entrant: `fit` installs the handlers itself; the entry point wraps fit and the teardown after it.
        """
        if self._handling_signals:
            yield
            return

        def request_stop(signum, frame):
            if self.should_stop:  # a second signal means: stop now
                raise KeyboardInterrupt
            self.should_stop = True
            print(f"\nbtrl: got signal {signum}; stopping now with a checkpoint (a second signal stops at once, "
                  "without one)", flush=True)
            log.info(f"env step {self.env_step}: got signal {signum}; stopping with a checkpoint")

        previous = {}
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, request_stop)
        except ValueError:  # not the main thread (e.g. some launchers): no handlers
            pass
        self._handling_signals = True
        try:
            yield
        finally:
            self._handling_signals = False
            for sig, handler in previous.items():
                signal.signal(sig, handler)
