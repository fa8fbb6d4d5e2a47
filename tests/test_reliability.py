"""Crash safety, numerical faults, collapse watch and reproducibility, mostly through the real CLI."""

from __future__ import annotations

import logging
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from btrl.callbacks import Checkpoint, CollapseWatch, load_checkpoint
from btrl.config_checks import check_overrides
from btrl.replay import EpisodeReplay
from btrl.train import build
from cli import ROOT, cli_env, read_metrics, train

INJECT = "+callbacks.inject._target_=btrl.callbacks.InjectNonFinite"


def start(*overrides: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "btrl.train", "experiment=smoke", *overrides], cwd=ROOT,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(condition, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"the run ended early:\n{proc.communicate()[1][-3000:]}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def episode_files(run_dir: Path) -> list[Path]:
    return sorted((run_dir / "episodes").glob("*.npz"))


def counters(run_dir: Path, name: str = "latest.pt") -> dict:
    return torch.load(run_dir / "checkpoints" / name, weights_only=False)["counters"]


def assert_no_duplicate_steps(run_dir: Path) -> None:
    metrics = read_metrics(run_dir)
    for tag in ("train/return", "eval/return", "train/updates"):
        steps = [m[tag if tag == "train/updates" else "step"] for m in metrics if tag in m]
        assert steps == sorted(set(steps)), (tag, steps)
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    steps = [e.step for e in acc.Scalars("train/return")]
    assert steps == sorted(set(steps)), steps


# -------------------------------------------------------------------------------- crash safety
@pytest.mark.slow
def test_sigkill_then_resume_loses_nothing(tmp_path):
    run_dir = tmp_path / "run"
    proc = start("trainer.steps=2000", f"hydra.run.dir={run_dir}")
    latest = run_dir / "checkpoints" / "latest.pt"
    try:  # kill between checkpoints (every 200 env steps, 2 episodes): after an odd number of episodes
        wait_for(lambda: latest.exists() and len(episode_files(run_dir)) % 2 == 1, proc)
    finally:
        proc.kill()
        proc.communicate()
    on_disk = episode_files(run_dir)
    saved = counters(run_dir)
    assert saved["env_step"] % 200 == 0 and saved["episodes"] == len(on_disk) - 1
    target = saved["env_step"] + 200
    # Steps and log interval may change on resume.
    train("experiment=smoke", f"resume={run_dir}", f"trainer.steps={target}", "trainer.log_every=1")
    final = counters(run_dir)
    assert final["env_step"] == target
    assert final["update_step"] == target // 50  # 2 updates per 100 env steps, as if never killed
    assert final["episodes"] == target // 100
    # The episode finished after the checkpoint is set aside, kept and not trained on: the resumed run collects
    # that stretch again, so the replay holds what an unbroken run's would (replay/frames counts the cache).
    assert len(episode_files(run_dir)) == final["episodes"]
    aside = sorted((run_dir / "episodes" / f"after_step_{saved['env_step']}").glob("*.npz"))
    assert [p.name for p in aside] == [on_disk[-1].name]
    first_after = [m for m in read_metrics(run_dir) if "train/return" in m and m["step"] > saved["env_step"]][0]
    assert first_after["replay/frames"] == (saved["episodes"] + 1) * 51
    assert "1 episode(s) finished after the checkpoint" in (run_dir / "train.log").read_text()
    assert_no_duplicate_steps(run_dir)


def test_a_resumed_run_samples_on_sets_later_episodes_aside_and_resets_its_envs_anew(tmp_path):
    """The replay's sampling stream is in the checkpoint: a resumed run draws the batches the run would have."""
    cfg = check_overrides(["experiment=smoke", "trainer.steps=200", "callbacks.evaluate=null"])

    def fit(cfg):
        trainer, agent, train_env, eval_env, replay, loggers, checkpoint = build(cfg, tmp_path)
        try:
            trainer.fit(agent, train_env, eval_env, replay, loggers, tmp_path, action_repeat=2, checkpoint=checkpoint)
        finally:
            loggers.close()
            train_env.close()
            eval_env.close()
        return replay

    whole = fit(cfg)
    assert counters(tmp_path)["update_step"] == 4 and whole.total_episodes == 2
    # An episode finished after the checkpoint (a copy under the next index), as a kill between checkpoints leaves.
    first = episode_files(tmp_path)[0]
    later = first.with_name(re.sub(r"-000000-", "-000002-", first.name))
    shutil.copy(first, later)
    cfg.resume = str(tmp_path)
    resumed = fit(cfg)  # at its last step already: it only restores the checkpoint
    assert resumed.total_episodes == 2 and resumed.next_index == 2
    assert [p.name for p in (tmp_path / "episodes" / "after_step_200").iterdir()] == [later.name]
    for _ in range(3):
        expected, got = whole.sample(4, 8), resumed.sample(4, 8)
        assert all(np.array_equal(expected[k], got[k]) for k in expected)
    # On to step 300: the resumed envs reset from a seed of their own, so its episode does not repeat the first.
    cfg.trainer.steps = 300
    fit(cfg)
    starts = [np.load(path)["state"][0] for path in episode_files(tmp_path)]
    assert len(starts) == 3 and not np.allclose(starts[2], starts[0]) and not np.allclose(starts[1], starts[0])


@pytest.mark.slow
def test_sigterm_stops_with_a_final_checkpoint_and_the_printed_command_continues(tmp_path):
    run_dir = tmp_path / "run"
    proc = start("trainer.steps=600", f"hydra.run.dir={run_dir}")
    try:
        wait_for(lambda: len(episode_files(run_dir)) >= 2, proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert "got signal 15" in out and "stopped by a signal" in out
    saved = counters(run_dir)
    stopped_at = int(re.search(r"env steps (\d+), updates (\d+)", out)[1])
    assert saved["env_step"] == stopped_at and 200 <= stopped_at < 600 and saved["update_step"] >= 2
    assert max(m["step"] for m in read_metrics(run_dir)) <= saved["env_step"]
    # The stop message's command, run as printed (btrl-train is this interpreter's btrl.train), finishes the run.
    command = shlex.split(re.search(r"continue with: (btrl-train [^)]*)\)", out)[1])
    assert command[1:] == [f"resume={run_dir}"]
    train(*command[1:])
    assert counters(run_dir)["env_step"] == 600 and counters(run_dir)["update_step"] == 12


@pytest.mark.slow
def test_a_stop_signal_during_an_evaluation_stops_within_seconds_and_the_resumed_run_does_it(tmp_path):
    """The evaluation at step 200 would take minutes (400 episodes); Ctrl-C abandons it, the probe after it and
    the final one. Resumed, the run first plays the evaluation and the probe it owes at step 200, once each."""
    run_dir = tmp_path / "run"
    probe = "callbacks.probe={_target_:btrl.probe.Probe,every:200,episodes:1,train_episodes:2}"
    proc = start("trainer.steps=600", "callbacks.evaluate.every=200", "callbacks.evaluate.episodes=400", probe,
                 f"hydra.run.dir={run_dir}")
    try:
        wait_for(lambda: len(episode_files(run_dir)) >= 2, proc)  # step 200: its evaluation starts now
        time.sleep(1.0)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        took = time.monotonic() - sent
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert took < 15, took
    saved = counters(run_dir)
    assert saved["env_step"] == 200  # the checkpoint of the stop
    assert saved["owed"] == ["evaluate", "probe"]  # the probe came after the step's checkpoint: saved again
    assert not [m for m in read_metrics(run_dir) if "eval/return" in m]  # no partial or final evaluation row
    assert "evaluation abandoned by the stop signal" in (run_dir / "train.log").read_text()

    train("experiment=smoke", f"resume={run_dir}", "trainer.steps=200", "callbacks.evaluate.episodes=1")
    metrics = read_metrics(run_dir)
    assert [m["step"] for m in metrics if "eval/return" in m] == [200]
    assert [m["step"] for m in metrics if "probe/state/r2" in m] == [200]
    assert counters(run_dir)["owed"] == [] and counters(run_dir)["env_step"] == 200
    assert "the evaluation a stop signal cut off, again" in (run_dir / "train.log").read_text()


def test_signal_handlers_stay_installed_through_the_final_checkpoint(tmp_path):
    """A signal during on_fit_end is btrl's (a stop request, then 'at once'), not the default handler's."""
    cfg = check_overrides(["experiment=smoke", "trainer.steps=100", "trainer.prefill=100"])
    trainer, agent, train_env, eval_env, replay, loggers, checkpoint = build(cfg, tmp_path)
    seen = []

    class SignalsAtTheEnd:
        def on_fit_end(self, trainer):
            os.kill(os.getpid(), signal.SIGTERM)
            seen.append(trainer.should_stop)
            with pytest.raises(KeyboardInterrupt):  # the second signal stops at once
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1.0)

    trainer.callbacks.insert(0, SignalsAtTheEnd())
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: seen.append("not btrl's handler"))
    try:
        trainer.fit(agent, train_env, eval_env, replay, loggers, tmp_path, action_repeat=2)
    finally:
        signal.signal(signal.SIGTERM, previous)
        loggers.close()
        train_env.close()
        eval_env.close()
    assert seen == [True]
    assert counters(tmp_path)["env_step"] == 100  # the final checkpoint was still written


def test_truncated_checkpoint_falls_back_to_previous(tmp_path):
    trainer = SimpleNamespace(run_dir=tmp_path, env_step=0, loggers=SimpleNamespace(flush=lambda: None))
    checkpoint = Checkpoint(every=1)
    for step in (100, 200):
        trainer.env_step = step
        trainer.state_dict = lambda s=step: {"agent": {}, "optimizers": {}, "counters": {"env_step": s}, "rng": {}}
        checkpoint.save(trainer)
    latest = Checkpoint.path(tmp_path)
    assert load_checkpoint(tmp_path)["counters"]["env_step"] == 200
    latest.write_bytes(latest.read_bytes()[:50])  # torn
    with pytest.warns(UserWarning) as record:
        state = load_checkpoint(tmp_path)
    assert state["counters"]["env_step"] == 100
    assert any(f"checkpoint {latest} is unreadable" in str(w.message) for w in record)
    Checkpoint.path(tmp_path, "previous.pt").write_bytes(b"garbage")
    with pytest.warns(UserWarning) as record:
        assert load_checkpoint(tmp_path) is None
    assert [str(w.message).split(" is unreadable")[0] for w in record] == [
        f"checkpoint {latest}", f"checkpoint {latest.with_name('previous.pt')}"]


def test_corrupt_episode_is_skipped_with_a_warning(tmp_path):
    replay = EpisodeReplay(tmp_path, capacity_frames=1000)
    for _ in range(3):
        replay.add_episode({"obs": np.zeros((11, 8, 8, 3), np.uint8), "action": np.zeros((11, 2), np.float32),
                            "reward": np.zeros(11, np.float32), "is_first": np.arange(11) == 0,
                            "is_terminal": np.zeros(11, bool)})
    bad = sorted(tmp_path.glob("*.npz"))[1]
    bad.write_bytes(bad.read_bytes()[:100])
    with pytest.warns(UserWarning, match=f"skipping episode file {bad}"):
        assert EpisodeReplay(tmp_path).load() == 2


# ------------------------------------------------------------------------------ numerical faults
@pytest.mark.slow
def test_one_nan_update_is_skipped_and_counted(tmp_path):
    train("experiment=smoke", "trainer.steps=300", INJECT, "+callbacks.inject.updates=[3]",
          f"hydra.run.dir={tmp_path}")
    assert counters(tmp_path)["skipped_updates"] == 1 and counters(tmp_path)["update_step"] == 6
    skipped = [m["train/skipped_updates"] for m in read_metrics(tmp_path) if "train/skipped_updates" in m]
    assert max(skipped) == 1 and skipped[-1] == 1
    losses = [m["loss/model"] for m in read_metrics(tmp_path) if "loss/model" in m]
    assert all(np.isfinite(v) for v in losses if v is not None)


@pytest.mark.slow
def test_nan_streak_stops_the_run_and_keeps_the_checkpoint(tmp_path):
    proc = train("experiment=smoke", INJECT, "+callbacks.inject.every_from=0", "trainer.max_nonfinite=3",
                 "callbacks.checkpoint.every=100", f"hydra.run.dir={tmp_path}", check=False)
    assert proc.returncode == 3, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert lines[0].startswith("btrl: error: 3 updates in a row had non-finite values in loss/model")
    assert "last good checkpoint" in lines[0]
    saved = counters(tmp_path)  # written at step 100 (after 2 skipped updates), readable, not overwritten
    assert saved["env_step"] == 100 and saved["skipped_updates"] == 2
    assert not (tmp_path / "checkpoints" / "previous.pt").exists()


# ------------------------------------------------------------------------------- collapse watch
def test_collapse_watch_warns_once_with_the_step(caplog):
    watch = CollapseWatch(max_rank=1.1)
    trainer = SimpleNamespace(env_step=0, update_step=0)
    healthy = {"diagnostics/feat/effective_rank": 12.0, "diagnostics/embed/effective_rank": 9.0,
               "diagnostics/feat/dead_dims": 0.0}
    collapsed = {"diagnostics/feat/effective_rank": 1.0, "diagnostics/feat/dead_dims": 16.0,
                 "diagnostics/embed/effective_rank": float("nan")}
    with caplog.at_level(logging.WARNING, logger="btrl.callbacks"):
        for step, metrics in [(100, healthy), (200, {"loss/model": 1.0}), (300, collapsed), (400, collapsed)]:
            trainer.env_step = trainer.update_step = step
            watch.on_log(trainer, metrics)
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 1, messages
    assert "diagnostics/feat/effective_rank = 1.000, 16 dead dimensions at env step 300" in messages[0]
    assert watch.warned == {"feat": 300}


def test_collapse_watch_is_a_default_callback():
    from btrl.config_checks import check_overrides

    assert check_overrides([]).callbacks.collapse_watch._target_ == "btrl.callbacks.CollapseWatch"


# ------------------------------------------------------------------------------ reproducibility
def losses(run_dir: Path) -> list[dict]:
    return [{k: v for k, v in m.items() if k not in ("time", "env/fps")} for m in read_metrics(run_dir)]


@pytest.mark.slow
def test_same_seed_same_losses_and_returns_and_a_torn_resume(tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    # Side by side (one torch thread each, as cli_env sets): half the wall time on two cores, same numbers.
    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(lambda run_dir: train("experiment=smoke", "trainer.steps=300", f"hydra.run.dir={run_dir}"),
                      runs))
    a, b = losses(runs[0]), losses(runs[1])
    assert any("loss/model" in m for m in a) and any("eval/return" in m for m in a)
    assert a == b  # every loss, metric and evaluation return, exactly
    # The same run with a torn latest.pt and a corrupt episode resumes from previous.pt (step 200).
    run_dir = runs[1]
    latest = run_dir / "checkpoints" / "latest.pt"
    latest.write_bytes(latest.read_bytes()[:1000])
    episode = episode_files(run_dir)[0]
    episode.write_bytes(b"PK\x03\x04 torn")
    env = dict(cli_env(), PYTHONWARNINGS="default")
    proc = train("experiment=smoke", f"resume={run_dir}", "trainer.steps=300", env=env)
    assert f"checkpoint {latest} is unreadable" in proc.stderr and "resuming from" in proc.stderr
    assert f"skipping episode file {episode}" in proc.stderr
    assert counters(run_dir)["env_step"] == 300 and counters(run_dir)["update_step"] == 6
    assert_no_duplicate_steps(run_dir)
    shutil.rmtree(runs[0])
