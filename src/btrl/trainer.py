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
from btrl.rollout import seed_everything  # below trainer and evaluate

log = logging.getLogger(__name__)


class NonFiniteError(RuntimeError):
    """Raised after too many consecutive updates with a non-finite loss or gradient."""


def _skips_on_device(optimizer: torch.optim.Optimizer) -> bool:
    """Whether `optimizer` can skip a step on the device: a fused Adam(W) whose state exists (a first step
    would create it even when skipped)."""
    return (isinstance(optimizer, (torch.optim.Adam, torch.optim.AdamW)) and bool(optimizer.state)
            and all(group.get("fused") for group in optimizer.param_groups))


def resolve_device(device: str) -> torch.device:
    """'auto' picks CUDA when present, else CPU; `cuda:N` is made the process's current CUDA device."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    resolved = torch.device(device)
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={device}, but torch {torch.__version__} sees no CUDA device "
                          "(torch.cuda.is_available() is False)")
    if resolved.type == "cuda" and resolved.index is not None:
        # What names no index (cuBLAS/cuDNN handles, torch.cuda.* calls, a tensor made on "cuda") goes to the
        # current device, GPU 0 unless set: without this a cuda:1 run also allocates and computes on GPU 0.
        torch.cuda.set_device(resolved)
    return resolved


class Trainer:
    """Collects experience, updates the agent on replayed sequences, and drives the callbacks."""

    def __init__(self, steps: int = 500_000, prefill: int = 5000, train_every: int = 1000,
                 train_ratio: float = 0.1, pretrain: int = 0, batch_size: int = 50, batch_length: int = 50,
                 behavior_updates: int = 1, log_every: int = 100, precision: str = "32", max_nonfinite: int = 10,
                 num_envs: int = 1, tf32: bool = True, cudnn_benchmark: bool = True, device: str = "auto",
                 callbacks: Iterable[Any] = (), label: str | None = None):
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
        for name, value in {"tf32": tf32, "cudnn_benchmark": cudnn_benchmark}.items():
            if not isinstance(value, bool):
                raise ConfigError(f"trainer.{name} must be true or false, got {value!r}")
        self.steps, self.prefill, self.train_every, self.train_ratio = steps, prefill, train_every, train_ratio
        self.pretrain = pretrain
        self.batch_size, self.batch_length, self.log_every = batch_size, batch_length, log_every
        self.behavior_updates = behavior_updates  # actor-critic updates per world-model update
        self.max_nonfinite, self.num_envs = max_nonfinite, num_envs
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)  # "32" or "bf16"
        self.tf32, self.cudnn_benchmark = tf32, cudnn_benchmark
        self._configure_backends()
        self.callbacks = list(callbacks)
        self.label = label  # e.g. "job 3: btrl cheetah_run s1" in a multirun: names the progress bar
        # Counters saved in checkpoints.
        self.env_step = 0
        self.update_step = 0
        self.episodes = 0
        # Non-finite updates: counted on the device inside an update (no host sync), read back by
        # `_sync_health` at log steps, burst ends and when a streak could have reached max_nonfinite.
        self._skipped, self._streak, self._hit = 0, 0, -1  # as of the last sync (_hit: update of a full streak)
        self._skipped_logged = 0
        self._unsynced = 0  # updates recorded on the device since then
        self._health: Tensor | None = None  # (3,) int64 on the device: skipped since the sync, streak, update hit
        self._bad: dict[str, Tensor] = {}  # name -> () bool: non-finite in the last skipped update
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
        self.update_seconds = 0.0  # wall time in update bursts since this fit started (the progress bar's ETA)
        self._seed = 0
        self._handling_signals = False

    def _configure_backends(self) -> None:
        """On CUDA: TF32 matmuls and convolutions, and cuDNN's autotuner, unless turned off (`trainer.tf32=false
        trainer.cudnn_benchmark=false`, for runs that repeat bit for bit); nothing on a CPU."""
        if self.device.type != "cuda":
            return
        # TF32 keeps float32's range with a 10-bit mantissa in matmuls: ~2x faster on Ampere and later.
        torch.set_float32_matmul_precision("high" if self.tf32 else "highest")
        torch.backends.cudnn.allow_tf32 = self.tf32
        # The autotuner picks the fastest convolution per shape; its choice can differ between runs.
        torch.backends.cudnn.benchmark = self.cudnn_benchmark

    @property
    def skipped_updates(self) -> int:
        """Updates skipped for a non-finite loss or gradient, over the run (reading it syncs the device)."""
        self._sync_health(check=False)
        return self._skipped

    @skipped_updates.setter
    def skipped_updates(self, value: int) -> None:
        self._sync_health(check=False)
        self._skipped = self._skipped_logged = value

    @property
    def nonfinite_streak(self) -> int:
        """Consecutive skipped updates up to the last one (reading it syncs the device)."""
        self._sync_health(check=False)
        return self._streak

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
        # A resumed run's envs reset from a seed of its own (the run's and its episode count), not the run's first.
        reset_seed = None if checkpoint is None else int(
            np.random.SeedSequence([self._seed, checkpoint["counters"]["episodes"]]).generate_state(1)[0])
        self.collector = Collector(train_envs, self.agent, self.device, seed=self._seed, reset_seed=reset_seed)
        self.optimizers = agent.configure_optimizers()
        if checkpoint is not None:
            self.load_state_dict(checkpoint)
        self.update_seconds = 0.0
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
        start = time.perf_counter()
        try:
            for _ in range(max(0, self._updates_owed(self.env_step) - self.update_step)):
                self.update()
                if self.should_stop:
                    break
            self._sync_health()  # one read per burst: the skip count is logged at the step it happened
        finally:
            self.update_seconds += time.perf_counter() - start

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
        consecutive-skip count is of updates, not of optimizer steps).

        No host sync outside log steps: a non-finite step is skipped on the device (`_step`) and counted there;
        the counts are read every `log_every` updates, at the end of a burst, and whenever the streak could
        have reached `max_nonfinite` since the last read, so the run still stops at exactly that update.
        """
        log_now = (self.update_step + 1) % self.log_every == 0
        self._anneal_learning_rates()
        batch = self._batch_to_device(self.replay.sample(self.batch_size, self.batch_length))
        with self._autocast():
            losses, metrics = self.agent.training_step(batch, diagnostics=log_now)
        self._call("on_before_backward", losses=losses)
        norms, finite, bad = self._step(losses)
        for _ in range(self.behavior_updates - 1):
            # Run even after a skipped step (masked, as deciding would need a sync); rare, so cheap.
            with self._autocast():
                losses, behavior_metrics = self.agent.behavior_step()
            step_norms, finite, step_bad = self._step(losses, finite)
            norms.update(step_norms)
            bad.update({k: v | bad[k] if k in bad else v for k, v in step_bad.items()})
            metrics.update(behavior_metrics)  # the last behaviour update's, as logged for one update
        self._record_health(finite, bad)
        self.update_step += 1
        if log_now or self._streak + self._unsynced >= self.max_nonfinite:
            self._sync_health()
        metrics.update({f"grad_norm/{name}": norm.detach() for name, norm in norms.items()})
        if log_now:
            self._log_update(metrics)
        return metrics

    def _autocast(self) -> contextlib.AbstractContextManager:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def _step(self, losses: dict[str, Tensor], finite_so_far: Tensor | None = None
              ) -> tuple[dict[str, Tensor], Tensor, dict[str, Tensor]]:
        """Backward and clip for the optimizers named in `losses`, and their step if every loss and gradient
        norm is finite (and `finite_so_far`, the update's earlier steps' flag, is true).

        Returns the norms, the update's flag so far (() bool on the device) and which values were non-finite.
        """
        specs = {name: self.optimizers[name] for name in losses}
        for spec in specs.values():
            spec.optimizer.zero_grad(set_to_none=True)
        # One backward for all: each loss's graph reaches only its own optimizer's parameters
        # (the behaviour learner freezes the world model and critic while it imagines).
        torch.stack([loss.float() for loss in losses.values()]).sum().backward()
        norms = {name: torch.nn.utils.clip_grad_norm_(spec.params, spec.clip) for name, spec in specs.items()}
        bad = {**{f"loss/{k}": ~torch.isfinite(v.detach().float()).all() for k, v in losses.items()},
               **{f"grad_norm/{k}": ~torch.isfinite(v) for k, v in norms.items()}}
        finite = ~torch.stack(list(bad.values())).any()  # ()
        if finite_so_far is not None:
            finite = finite & finite_so_far
        if all(_skips_on_device(spec.optimizer) for spec in specs.values()):
            # Fused Adam reads GradScaler's found_inf on the device and leaves parameters and moments as they
            # were where it is 1: a skipped step without a host sync.
            found_inf = (~finite).float()
            for spec in specs.values():
                spec.optimizer.found_inf = found_inf
                try:
                    spec.optimizer.step()
                finally:
                    del spec.optimizer.found_inf
        elif bool(finite):  # a host sync: another optimizer, or one whose state a first step would create
            for spec in specs.values():
                spec.optimizer.step()
        return norms, finite, bad

    def _record_health(self, finite: Tensor, bad: dict[str, Tensor]) -> None:
        """Count a skipped update and the streak on the device; mark the update where it reached max_nonfinite."""
        if self._health is None:
            self._health = torch.tensor([0, self._streak, -1], dtype=torch.int64, device=self.device)
        skipped = (~finite).long()
        streak = (self._health[1] + 1) * skipped
        first_full = (streak >= self.max_nonfinite) & (self._health[2] < 0)
        hit = torch.where(first_full, self.update_step, self._health[2])
        self._health = torch.stack([self._health[0] + skipped, streak, hit])
        self._bad = {k: torch.where(finite, self._bad.get(k, v), v) for k, v in bad.items()}
        self._unsynced += 1

    def _sync_health(self, check: bool = True) -> None:
        """Read the device's skip counts (one host sync); with `check`, log new skips and raise NonFiniteError
        when a streak reached max_nonfinite."""
        if self._health is not None and self._unsynced:
            skipped, self._streak, self._hit = self._health.tolist()
            self._skipped += skipped
            self._health = torch.stack([torch.zeros_like(self._health[0]), self._health[1], self._health[2]])
            self._unsynced = 0
        if not check:
            return
        if self._skipped != self._skipped_logged:
            self._skipped_logged = self._skipped
            self.loggers.log_scalars({"train/skipped_updates": self._skipped}, self.env_step)
        if self._hit >= 0:
            names = [k for k, v in zip(self._bad, torch.stack(list(self._bad.values())).tolist()) if v]
            raise NonFiniteError(
                f"{self.max_nonfinite} updates in a row had non-finite values in {', '.join(names)} "
                f"(at env step {self.env_step}, update {self._hit}); the last good checkpoint "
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
        from btrl.rollout import eval_seed, play_episodes

        # Every evaluation plays the same episodes (eval env and torch from the run's eval seed, torch in a
        # fork): `btrl-eval` replays it from the checkpoint, and evaluating leaves training's RNG untouched.
        with evaluating_with(self.agent.behavior, policy, "an evaluation's policy"):
            played = play_episodes(self.agent, self.eval_env, self.device, episodes, eval_seed(self._seed),
                                   record=int(record), should_stop=lambda: self.should_stop)
        if played is None:
            log.info(f"env step {self.env_step}: evaluation abandoned by the stop signal")
            return {}
        returns, videos = played
        frames = videos[0] if videos else None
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
                    # The training device's generator only: a checkpoint of a 2-GPU machine resumes on 1 GPU.
                    "cuda": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
                    "noise": None if self.collector.noise is None else self.collector.noise.state_dict()},
            # Where the replay's sampling stream is, and the episode files this state has seen (later ones are
            # set aside on resume: btrl.train.build).
            "replay": {"sampling": self.replay.sampling_state, "next_index": self.replay.next_index},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict()`."""
        if "exported_from" in state:  # btrl.restore.export_policy kept the weights only
            raise ConfigError(f"this checkpoint is a policy exported from run {state['exported_from']}: it has no "
                              "optimiser or RNG state to resume training from; resume that run instead")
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
        if "replay" in state:  # older checkpoints: the replay samples from its seed again
            self.replay.sampling_state = state["replay"]["sampling"]
        if rng.get("noise") is not None and self.collector.noise is not None:
            self.collector.noise.load_state_dict(rng["noise"])
        cuda_state = rng.get("cuda")
        if cuda_state is not None and self.device.type == "cuda":
            if isinstance(cuda_state, (list, tuple)):  # older checkpoints: every visible GPU's (get_rng_state_all)
                index = self.device.index or 0
                cuda_state = cuda_state[index] if index < len(cuda_state) else cuda_state[0]
            torch.cuda.set_rng_state(cuda_state, self.device)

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
