"""Every row of the README's bad-input table: bad input fails before training, in one line that names the problem."""

from __future__ import annotations

import re
from collections import namedtuple
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from btrl.config_checks import check_disk_space, check_overrides, replay_bytes
from btrl.errors import ConfigError
from btrl.train import _instantiate, _resume_config, precheck
from cli import ROOT, cli_env, train


def fails(args: list[str], match: str) -> str:
    """The ConfigError message of `btrl-train args` checked in-process (what main() runs before Hydra)."""
    with pytest.raises(ConfigError, match=match) as info:
        precheck(["experiment=smoke", *args])
    message = str(info.value)
    assert "\n" not in message
    return message


def write_video(path: Path, frames: int) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (32, 32))
    for i in range(frames):
        writer.write(np.full((32, 32, 3), 20 * i, np.uint8))
    writer.release()
    return path


# ------------------------------------------------------------------------------- names and keys
@pytest.mark.parametrize("arg, match", [
    ("objective=btrll", r"unknown objective 'btrll' \(did you mean: btrl, btrl_r2\?\); "
                        r"valid: btrl, btrl_r2, cvrl, dreamer, none, tpc"),
    ("task=cheeta_run", r"unknown task 'cheeta_run' \(did you mean: cheetah_run\?\)"),
    ("model=tinny", r"unknown model 'tinny' \(did you mean: tiny\?\)"),
    ("task.name=cheeta_run", r"unknown task 'cheeta_run' \(did you mean: cheetah_run\?\)"),
    ("trainer.stepz=5", r"unknown config key 'trainer.stepz' \(did you mean: trainer.steps"),
    ("objectiv.weight=1", r"unknown config key 'objectiv.weight' \(did you mean: objective.weight"),
    ("trainer.steps=[1,", r"cannot parse the command line"),
    ("background.mask=red", r"unknown background.mask 'red' \(did you mean: red_key"),
    ("objective=BTRL", r"unknown objective 'BTRL' \(did you mean: btrl\?\)"),
    ("model=Tiny", r"unknown model 'Tiny' \(did you mean: tiny\?\)"),
    ("steps=1000", r"unknown config key 'steps' \(did you mean: trainer.steps\?\)"),
    ("task=cheeta_run", r"any other dm_control task: task.name=<domain_task>"),
])
def test_unknown_names_and_keys_get_close_matches(arg, match):
    fails([arg], match)


def test_sweeps_check_every_option():
    with pytest.raises(ConfigError, match=r"unknown objective 'cvr' \(did you mean: cvrl\?\)"):
        precheck(["-m", "experiment=smoke", "objective=btrl,cvr"])
    precheck(["-m", "experiment=smoke", "objective=btrl,cvrl", "seed=0,1"])  # a good sweep passes


def test_added_keys_and_hydra_options_are_left_alone():
    cfg = check_overrides(["experiment=smoke", "+callbacks.inject._target_=btrl.callbacks.InjectNonFinite",
                           "hydra.run.dir=/tmp/x"])
    assert cfg.callbacks.inject._target_ == "btrl.callbacks.InjectNonFinite"
    assert check_overrides(["--cfg", "job"]) is None  # Hydra's own flags: Hydra's business


# ------------------------------------------------------------------------------------- values
@pytest.mark.parametrize("arg, match", [
    ("env.size=0", "env.size must be a positive integer, got 0"),
    ("model.deter=1.5", "model.deter must be a positive integer, got 1.5"),
    ("trainer.batch_size=-4", "trainer.batch_size must be a positive integer, got -4"),
    ("objective.proj_dim=abc", "objective.proj_dim must be a positive integer, got 'abc'"),
    ("objective.lambd=-0.1", r"objective.lambd must be a number >= 0, got -0.1"),
    ("objective.weight=-1", "objective.weight must be a number >= 0, got -1"),
    ("behavior.lambda_=1.5", r"behavior.lambda_ must be a number in \[0, 1\], got 1.5"),
    ("agent.model_lr=0", "agent.model_lr must be a positive number, got 0"),
    ("trainer.batch_length=80", r"trainer.batch_length \(80\) is longer than an episode \(51 frames"),
    ("env.episode_length=101", r"env.episode_length \(101\) must be a multiple of env.action_repeat \(2\)"),
])
def test_bad_values(arg, match):
    fails([arg], match)


@pytest.mark.parametrize("node, match", [
    ({"_target_": "btrl.callbacks.Evaluate", "every": 0}, "callbacks.evaluate.every must be a positive integer"),
    ({"_target_": "btrl.trainer.Trainer", "precision": "16"}, "trainer.precision must be '32', 'bf16' or 'auto'"),
    ({"_target_": "btrl.callbacks.InjectNonFinit"}, "Error locating target 'btrl.callbacks.InjectNonFinit'"),
])
def test_bad_values_found_when_a_part_is_built(node, match):
    with pytest.raises(ConfigError, match=match):
        _instantiate(OmegaConf.create(node))


# -------------------------------------------------------------------------------- backgrounds
def test_background_path_without_source():
    fails(["background=path"], r"background.source is not set")


def test_background_folder_missing(tmp_path):
    fails([f"background.source={tmp_path / 'nope'}"], r"background folder '.*nope' does not exist")


def test_background_folder_empty(tmp_path):
    fails([f"background.source={tmp_path}"], r"holds no frame folders .* and no video files")


def test_background_only_unreadable_files(tmp_path):
    (tmp_path / "a.mp4").write_bytes(b"not a video")
    (tmp_path / "b.mp4").write_bytes(b"")
    fails([f"background.source={tmp_path}"], r"no usable video files \(a.mp4: no decoder opens it; b.mp4:")


def test_background_only_unreadable_images(tmp_path):
    (tmp_path / "clip").mkdir()
    (tmp_path / "clip" / "0001.jpg").write_bytes(b"not a jpeg")
    fails([f"background.source={tmp_path}"], r"no usable frame folders \(clip: no readable frame")


def test_background_video_without_frames_is_skipped_with_a_warning(tmp_path):
    for name in ("a", "b", "c", "d"):
        write_video(tmp_path / f"{name}.mp4", 3)
    write_video(tmp_path / "empty.mp4", 0)
    with pytest.warns(UserWarning, match="skipping empty.mp4"):
        precheck(["experiment=smoke", f"background.source={tmp_path}"])


def test_background_video_without_frames_alone(tmp_path):
    write_video(tmp_path / "empty.mp4", 0)
    fails([f"background.source={tmp_path}"], r"no usable video files \(empty.mp4:")


def test_background_one_video_cannot_split(tmp_path):
    write_video(tmp_path / "only.mp4", 3)
    fails([f"background.source={tmp_path}"], r"no (train|eval) videos \(1 usable video\(s\) in all")


# ------------------------------------------------------------------------------------- resume
def test_resume_of_a_missing_directory(tmp_path):
    fails([f"resume={tmp_path / 'nope'}"], r"resume=.*nope: no such directory")


def test_resume_of_a_directory_that_is_not_a_run(tmp_path):
    fails([f"resume={tmp_path}"], r"not a btrl run directory \(no .hydra/config.yaml\)")


def test_resume_with_a_different_experiment_lists_the_differences(tmp_path):
    saved = check_overrides(["experiment=smoke"])
    (tmp_path / ".hydra").mkdir()
    OmegaConf.save(saved, tmp_path / ".hydra" / "config.yaml")
    _resume_config(tmp_path, check_overrides(["experiment=smoke", "trainer.steps=800", "trainer.log_every=5",
                                              "callbacks.evaluate.every=100"]))  # harmless: allowed
    with pytest.raises(ConfigError, match=r"objective._target_: .*Barlow.* -> .*InfoNCE.*") as info:
        _resume_config(tmp_path, check_overrides(["experiment=smoke", "objective=cvrl", "model.deter=32"]))
    assert "model.deter: 16 -> 32" in str(info.value)
    with pytest.raises(ConfigError, match=r"task.name: 'cheetah_run' -> 'walker_run'"):
        _resume_config(tmp_path, check_overrides(["experiment=smoke", "task=walker_run"]))


# ----------------------------------------------------------------------------------- disk space
def test_no_disk_space_reports_what_is_needed(tmp_path):
    cfg = check_overrides(["experiment=smoke", "trainer.steps=1000000"])
    needed = replay_bytes(1_000_000, 2, 100, 64)
    assert needed == (500_000 + 10_000) * (64 * 64 * 3 + 64)
    free = needed - 1
    fake = lambda path: namedtuple("usage", "total used free")(2 * needed, needed, free)  # noqa: E731
    with pytest.raises(ConfigError, match=r"needs about 5.87 GiB .* 5.87 GiB free"):
        check_disk_space(cfg, tmp_path / "run", disk_usage=fake)
    check_disk_space(cfg, tmp_path / "run", disk_usage=lambda p: fake(p)._replace(free=needed))


# ------------------------------------------------------------------- through the real CLI (slow)
def one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("btrl: error: "), proc.stderr[-3000:]
    return lines[0]


@pytest.mark.slow
def test_cli_unknown_objective_makes_no_run_directory(tmp_path):
    line = one_error_line(train("experiment=smoke", "objective=btrll", f"hydra.run.dir={tmp_path / 'run'}",
                                check=False))
    assert "did you mean: btrl, btrl_r2?" in line
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_cli_a_value_refused_after_hydra_made_the_directory_leaves_none(tmp_path):
    """trainer.precision is checked when the Trainer is built, inside the Hydra job: its folder is removed."""
    line = one_error_line(train("experiment=smoke", "trainer.precision=fp16", f"hydra.run.dir={tmp_path / 'run'}",
                                check=False))
    assert "trainer.precision must be '32', 'bf16' or 'auto', got 'fp16'" in line
    assert not (tmp_path / "run").exists()
    # The default layout runs/<date>/<time>_...: neither the run's folder nor an emptied date folder is left.
    cwd = tmp_path / "project"
    cwd.mkdir()
    one_error_line(train("experiment=smoke", "callbacks.evaluate.every=0", cwd=cwd, check=False))
    assert not (cwd / "runs").exists() or not any((cwd / "runs").iterdir())


@pytest.mark.slow
def test_cli_unknown_key(tmp_path):
    line = one_error_line(train("experiment=smoke", "trainer.stepz=5", f"hydra.run.dir={tmp_path}", check=False))
    assert "did you mean: trainer.steps" in line


@pytest.mark.slow
def test_cli_not_enough_disk(tmp_path):
    line = one_error_line(train("experiment=smoke", "replay.capacity_frames=1000000000000",
                                "trainer.steps=1000000000000", f"hydra.run.dir={tmp_path}", check=False))
    assert re.search(r"not enough disk space for the replay .* needs about \d+\.\d\d GiB", line), line
    assert not (tmp_path / "episodes").exists()


@pytest.mark.slow
def test_cli_full_error_shows_the_traceback(tmp_path):
    env = dict(cli_env(), HYDRA_FULL_ERROR="1")
    proc = train("experiment=smoke", "env.size=0", f"hydra.run.dir={tmp_path}", check=False, env=env)
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "env.size must be" in proc.stderr


def test_docs_table_lists_every_case():
    text = (ROOT / "docs" / "reliability.md").read_text()
    for needle in ("objective=btrll", "trainer.stepz", "env.size=0", "objective.lambd=-0.1", "batch_length",
                   "background.source", "resume=", "disk space", "HYDRA_FULL_ERROR", "did you mean",
                   "is not more than trainer.prefill"):
        assert needle in text, needle
