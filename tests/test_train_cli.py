"""End to end through the real CLI: each objective trains, evaluates, logs, checkpoints and resumes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from btrl.train import expand_args, with_saved_overrides
from cli import read_metrics, train

pytestmark = pytest.mark.slow


def tb_tags(run_dir: Path) -> tuple[dict, EventAccumulator]:
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc.Tags(), acc


@pytest.mark.parametrize("objective", ["btrl", "cvrl", "dreamer"])
def test_smoke_run_writes_everything(tmp_path, objective):
    run_dir = tmp_path / objective
    train("experiment=smoke", f"objective={objective}", f"hydra.run.dir={run_dir}")
    tags, acc = tb_tags(run_dir)
    for tag in ("train/return", "eval/return", "loss/model", "loss/actor", "loss/critic", "loss/kl", "env/fps"):
        assert tag in tags["scalars"], (tag, tags["scalars"])
    assert "eval/episode" in tags["images"]  # the evaluation video
    if objective == "dreamer":
        assert "world_model/open_loop" in tags["images"]
    if objective == "btrl":
        assert any("cross_correlation" in t for t in tags["images"]), tags["images"]
    assert all(torch.isfinite(torch.tensor(e.value)) for e in acc.Scalars("loss/model"))
    metrics = read_metrics(run_dir)
    assert any("eval/return" in m for m in metrics) and any("loss/model" in m for m in metrics)
    assert max(m["step"] for m in metrics) == 400
    assert (run_dir / "checkpoints" / "latest.pt").exists()
    episodes = sorted((run_dir / "episodes").glob("*.npz"))
    assert len(episodes) == 4  # 400 env steps / 100 per episode
    ckpt = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=False)
    assert ckpt["counters"]["env_step"] == 400 and ckpt["counters"]["update_step"] == 8


def test_resume_continues_counters(tmp_path):
    run_dir = tmp_path / "run"
    train("experiment=smoke", "model.deter=24", f"hydra.run.dir={run_dir}")
    # resume= alone reloads the run's own overrides (experiment=smoke model.deter=24; without them the config
    # would differ in what matters and the resume be refused); steps apply on top.
    train(f"resume={run_dir}", "trainer.steps=600")
    ckpt = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=False)
    assert ckpt["counters"]["env_step"] == 600
    assert ckpt["counters"]["update_step"] == 12  # 2 more per 100 env steps
    assert len(list((run_dir / "episodes").glob("*.npz"))) == 6
    steps = [m["step"] for m in read_metrics(run_dir) if "train/return" in m]
    assert steps == [100, 200, 300, 400, 500, 600]  # appended, nothing duplicated
    # The first start's Hydra record is kept, not overwritten by the resume.
    assert "resume" not in (run_dir / ".hydra" / "overrides.yaml").read_text()
    # train.log holds both starts; the resumed start's first progress line (env step 460, before its first
    # episode ends at 500) shows a live fps, not 0.
    log = (run_dir / "train.log").read_text()
    assert "env step 400 of 600: resuming" in log and "eval return" in log and "checkpoint" in log
    resumed = log[log.index("env step 400 of 600: resuming"):]
    fps = [int(f) for f in re.findall(r"env step 4\d\d/600 \(\d+%\): fps (\d+)", resumed)]
    assert fps and all(f > 0 for f in fps), resumed


def test_with_saved_overrides_puts_the_given_ones_on_top(tmp_path):
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text("seed: 0\n")
    (tmp_path / ".hydra" / "overrides.yaml").write_text(
        "- experiment=smoke\n- model.deter=24\n- +callbacks.inject.updates=[3]\n- hydra/launcher=joblib\n")
    assert with_saved_overrides([f"resume={tmp_path}", "trainer.steps=600", "callbacks.inject.updates=[5]"]) == [
        "experiment=smoke", "model.deter=24", "+callbacks.inject.updates=[5]", f"resume={tmp_path}",
        "trainer.steps=600"]
    assert with_saved_overrides(["experiment=smoke"]) == ["experiment=smoke"]  # no resume: unchanged


def test_a_suite_task_without_a_preset(tmp_path):
    """task=finger_spin: every domain_task of the suite runs through the task option (as task.name)."""
    assert expand_args(["task=finger_spin", "seed=1"]) == ["task.name=finger_spin", "seed=1"]
    assert expand_args(["task=walker_run"]) == ["task=walker_run"]  # a preset stays a preset
    run_dir = tmp_path / "run"
    train("experiment=smoke", "task=finger_spin", "trainer.steps=200", "callbacks.evaluate.every=200",
          f"hydra.run.dir={run_dir}")
    assert json.loads((run_dir / "run.json").read_text())["task"] == "finger_spin"
    assert read_metrics(run_dir)[-1]["step"] == 200


def test_resume_refuses_a_different_experiment(tmp_path):
    run_dir = tmp_path / "run"
    train("experiment=smoke", "trainer.steps=200", "callbacks.evaluate.every=200", f"hydra.run.dir={run_dir}")
    proc = train("experiment=smoke", f"resume={run_dir}", "objective=cvrl", check=False)
    assert proc.returncode != 0
    assert "objective" in proc.stderr and "Traceback" not in proc.stderr


def test_parallel_env_workers(tmp_path):
    """trainer.num_envs=2: two worker processes, the same schedules in env frames."""
    run_dir = tmp_path / "run"
    train("experiment=smoke", "trainer.num_envs=2", f"hydra.run.dir={run_dir}")
    ckpt = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=False)
    assert ckpt["counters"]["env_step"] == 400 and ckpt["counters"]["update_step"] == 8
    assert len(list((run_dir / "episodes").glob("*.npz"))) == 4  # 2 envs × 200 env steps / 100 per episode
    metrics = read_metrics(run_dir)
    assert sorted(m["step"] for m in metrics if "eval/return" in m) == [200, 400]
