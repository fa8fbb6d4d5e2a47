"""A run too short to train is refused in one line; the ETA counts the updates still owed; --help."""

from __future__ import annotations

import subprocess

import pytest

from btrl.config_checks import check_overrides, validate
from btrl.errors import ConfigError
from cli import ROOT, python, train


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("btrl: error: "), proc.stderr[-3000:]
    return lines[0]


# ------------------------------------------------------------------------- steps <= prefill
@pytest.mark.parametrize("args", [("trainer.steps=200",), ("experiment=smoke", "trainer.steps=100")])
def test_a_run_that_ends_within_its_prefill_is_refused_in_one_line(args, tmp_path):
    """`btrl-train trainer.steps=200` (prefill 5000) used to end with `updates 0, episodes 0`."""
    line = one_error_line(train(*args, f"hydra.run.dir={tmp_path / 'run'}", check=False))
    assert "is not more than trainer.prefill" in line and "train nothing" in line, line
    assert "lower trainer.prefill (e.g. trainer.prefill=" in line, line
    assert not (tmp_path / "run").exists()  # refused before Hydra made a run directory


def test_the_suggested_prefill_is_accepted():
    cfg = check_overrides(["experiment=smoke", "trainer.steps=100"])
    with pytest.raises(ConfigError, match=r"trainer.prefill=(\d+)") as info:
        validate(cfg)
    suggested = info.value.args[0].split("trainer.prefill=")[1].split(")")[0]
    validate(check_overrides(["experiment=smoke", "trainer.steps=100", f"trainer.prefill={suggested}"]))


def test_presets_leave_room_to_train():
    for experiment in sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml")):
        cfg = check_overrides([f"experiment={experiment}", "background=none"])
        assert cfg.trainer.steps > cfg.trainer.prefill, experiment


# ------------------------------------------------------------------------------------------- ETA
def test_remaining_time_counts_the_updates_still_owed():
    from btrl.callbacks import format_eta, remaining_seconds

    # Before any update has run, an owed update's cost is unknown: no number.
    assert remaining_seconds(45_000, 4600, 10.0, 5000, 0.0, 0) is None
    # 44k env steps at 0.02 s + 4500 updates at 1 s.
    assert remaining_seconds(44_000, 4500, 20.0, 1000, 100.0, 100) == pytest.approx(880 + 4500)
    # Nothing owed: the env steps alone; nothing left: 0.
    assert remaining_seconds(1000, 0, 10.0, 500, 0.0, 0) == pytest.approx(20.0)
    assert remaining_seconds(0, 0, 0.0, 0, 0.0, 0) == 0.0
    assert [format_eta(s) for s in (None, float("nan"), 10, 600, 5380)] == [
        "not known yet", "not known yet", "<1 min", "10 min", "1 h 30 min"]


def test_progress_eta_before_and_after_the_first_burst(monkeypatch, caplog):
    """A 50k run whose prefill runs at 500 fps, then 1 s per update and 50 policy steps/s."""
    from types import SimpleNamespace

    from btrl.callbacks import ProgressBar

    monkeypatch.setenv("BTRL_NO_PROGRESS", "1")
    now = [0.0]
    trainer = SimpleNamespace(steps=50_000, env_step=0, update_step=0, total_updates=4600, update_seconds=0.0,
                              fps=0.0, last_train_return=None, last_eval_return=None, label=None)
    bar = ProgressBar(log_every=0.02)  # a log line every 1000 env steps
    bar.clock = lambda: now[0]
    bar.on_fit_start(trainer)
    now[0], trainer.env_step = 10.0, 5000  # the prefill, before its burst
    with caplog.at_level("INFO", logger="btrl.callbacks"):
        bar.on_env_step(trainer)
    assert bar.eta(trainer) is None and "ETA not known yet" in caplog.text  # was "ETA 1 min"
    now[0], trainer.update_step, trainer.update_seconds = 110.0, 100, 100.0  # the first burst: 100 updates
    assert bar.eta(trainer) == pytest.approx(45_000 * 10 / 5000 + 4500 * 1.0)  # prefill's step cost till a step
    now[0], trainer.env_step = 130.0, 6000  # 1000 policy steps in 20 s
    eta = bar.eta(trainer)
    assert eta == pytest.approx(44_000 * 0.02 + 4500 * 1.0)  # 5380 s; the env-step rate alone said 16 min
    caplog.clear()
    with caplog.at_level("INFO", logger="btrl.callbacks"):
        bar.on_env_step(trainer)
    assert "ETA 1 h 30 min" in caplog.text


@pytest.mark.slow
def test_the_run_log_has_no_eta_before_the_first_update(tmp_path):
    train("experiment=smoke", "background=none", "trainer.steps=200", "callbacks.evaluate.every=200",
          f"hydra.run.dir={tmp_path}")
    lines = [line for line in (tmp_path / "train.log").read_text().splitlines() if "ETA" in line]
    prefill = [line for line in lines if "updates 0," in line]
    assert prefill and all(line.endswith("ETA not known yet") for line in prefill), lines
    assert lines[-1].endswith("ETA <1 min"), lines  # the last line: nothing left


# ------------------------------------------------------------------------------------------ --help
def test_help_opens_with_what_btrl_train_does():
    proc = python("-m", "btrl.train", "--help", timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    first = proc.stdout.lstrip().splitlines()[0]
    assert first.startswith("btrl-train: train a Dreamer-style agent"), first
    assert "powered by Hydra" not in proc.stdout
    assert "objective: btrl, btrl_r2" in proc.stdout and "btrl-train experiment=smoke" in proc.stdout
