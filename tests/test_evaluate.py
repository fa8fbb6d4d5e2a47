"""`btrl-eval RUN`: a checkpoint played without training, through the real console script."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from cli import python, read_metrics, train

pytestmark = pytest.mark.slow


def btrl_eval(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = python("-m", "btrl.evaluate", *args)
    if check and proc.returncode != 0:
        raise AssertionError(f"btrl-eval failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr[-3000:]}")
    return proc


def mp4_frames(path: Path) -> np.ndarray:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame[..., ::-1])
    capture.release()
    return np.stack(frames)


def fourcc(path: Path) -> str:
    capture = cv2.VideoCapture(str(path))
    code = int(capture.get(cv2.CAP_PROP_FOURCC))
    capture.release()
    return code.to_bytes(4, "little").decode().lower()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("eval") / "run"
    train("experiment=smoke", "trainer.steps=200", "callbacks.evaluate.every=200", "callbacks.log_video.every=200",
          f"hydra.run.dir={run_dir}")
    return run_dir


def test_eval_prints_mean_and_std_and_writes_json_and_mp4(run_dir):
    proc = btrl_eval(str(run_dir), "--episodes", "2")
    result = json.loads((run_dir / "eval" / "step200_eval_s10000.json").read_text())
    assert result["env_step"] == 200 and result["split"] == "eval" and result["seed"] == 10000
    assert len(result["returns"]) == 2 and all(0 <= r <= 50 for r in result["returns"])  # 50 agent steps
    assert result["mean"] == pytest.approx(np.mean(result["returns"]))
    assert f"return {result['mean']:.1f} ± {result['std']:.1f}" in proc.stdout
    assert [Path(p).name for p in result["videos"]] == ["step200_eval_s10000_ep0.mp4", "step200_eval_s10000_ep1.mp4"]
    frames = mp4_frames(Path(result["videos"][0]))
    assert fourcc(Path(result["videos"][0])) == "h264"  # H.264, what browsers play (PyAV's FFmpeg)
    assert frames.shape == (51, 64, 64, 3)  # 50 agent steps (100 env steps / action repeat 2) + the first frame
    assert frames.std() > 5  # a picture, not a blank
    # The same seed plays the same episodes.
    btrl_eval(str(run_dir), "--episodes", "2", "--out", str(run_dir / "again"), "--no-video")
    again = json.loads((run_dir / "again" / "step200_eval_s10000.json").read_text())
    assert again["returns"] == result["returns"] and again["videos"] == []


def test_eval_on_the_train_videos_sees_other_backgrounds(run_dir):
    btrl_eval(str(run_dir), "--episodes", "1", "--split", "train", "--seed", "3")
    train_frames = mp4_frames(run_dir / "eval" / "step200_train_s3_ep0.mp4")
    btrl_eval(str(run_dir), "--episodes", "1", "--seed", "3")
    eval_frames = mp4_frames(run_dir / "eval" / "step200_eval_s3_ep0.mp4")
    assert np.abs(train_frames[0].astype(int) - eval_frames[0].astype(int)).mean() > 10


def test_training_writes_its_evaluation_video_as_mp4(run_dir):
    assert [m["step"] for m in read_metrics(run_dir) if "eval/return" in m] == [200]
    assert mp4_frames(run_dir / "videos" / "eval_200.mp4").shape == (51, 64, 64, 3)
    assert fourcc(run_dir / "videos" / "eval_200.mp4") == "h264"


def test_eval_of_a_folder_without_a_checkpoint_is_one_line(tmp_path):
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text("seed: 0\n")
    proc = btrl_eval(str(tmp_path), check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("btrl-eval: error: ")
    assert "no readable checkpoint" in proc.stderr and proc.stderr.count("\n") == 1


def test_eval_policy_choice_is_refused_for_a_behaviour_that_only_plays_its_mode(run_dir):
    proc = btrl_eval(str(run_dir), "--policy", "sample", "--no-video", check=False)
    assert proc.returncode == 2 and "--policy needs" in proc.stderr and "ActorCritic" in proc.stderr


def test_a_dreamer_v3_run_logs_its_sampled_and_mean_policy_evaluations_and_btrl_eval_plays_either(tmp_path):
    run_dir = tmp_path / "v3"
    train("experiment=smoke", "behavior=dreamer_v3", "behavior.eval_policy=sample", "callbacks.evaluate.episodes=2",
          "callbacks.evaluate.extra_policies=[mean]", "trainer.steps=200", "callbacks.evaluate.every=200",
          f"hydra.run.dir={run_dir}")
    evals = [m for m in read_metrics(run_dir) if any(k.startswith("eval/") for k in m)]
    sampled = [m for m in evals if "eval/return" in m]
    mean = [m for m in evals if "eval/return_mean_policy" in m]
    assert [m["step"] for m in sampled] == [m["step"] for m in mean] == [200]
    assert 0 <= sampled[0]["eval/return"] <= 50 and 0 <= mean[0]["eval/return_mean_policy"] <= 50
    assert "eval/episodes" not in mean[0] and mean[0]["eval/return_mean_policy_std"] >= 0
    for policy in ("mean", "sample"):
        proc = btrl_eval(str(run_dir), "--episodes", "1", "--no-video", "--policy", policy)
        assert f"{policy} policy" in proc.stdout
    assert json.loads((run_dir / "eval" / "step200_eval_s10000.json").read_text())["policy"] == "mean"
    assert json.loads((run_dir / "eval" / "step200_eval_s10000_sample.json").read_text())["policy"] == "sample"


def test_extra_evaluation_policies_are_refused_for_dreamer_v1_before_training(tmp_path):
    proc = train("experiment=smoke", "callbacks.evaluate.extra_policies=[mean]", "trainer.steps=200",
                 f"hydra.run.dir={tmp_path / 'v1'}", check=False)
    assert proc.returncode != 0 and "extra_policies" in proc.stderr and "dreamer_v3" in proc.stderr
    assert not (tmp_path / "v1" / "metrics.jsonl").exists() or not read_metrics(tmp_path / "v1")


def test_eval_with_the_default_seed_replays_the_training_time_evaluation_of_the_checkpoint(run_dir):
    logged = [m for m in read_metrics(run_dir) if "eval/return" in m]
    btrl_eval(str(run_dir), "--episodes", "1", "--no-video", "--out", str(run_dir / "replay"))
    result = json.loads((run_dir / "replay" / "step200_eval_s10000.json").read_text())
    assert result["mean"] == pytest.approx(logged[-1]["eval/return"], abs=1e-4)


def test_eval_of_a_clean_run_replays_its_last_evaluation_and_says_clean_frames(tmp_path):
    # Two evaluations of two episodes: the second must not continue the first's episodes (as it once did).
    run_dir = tmp_path / "clean"
    train("experiment=smoke", "background=none", "trainer.steps=400", "callbacks.evaluate.every=200",
          "callbacks.evaluate.episodes=2", "callbacks.log_video=null", f"hydra.run.dir={run_dir}")
    logged = {m["step"]: m for m in read_metrics(run_dir) if "eval/return" in m}
    assert sorted(logged) == [200, 400]
    proc = btrl_eval(str(run_dir), "--episodes", "2", "--no-video")
    assert "2 episode(s) on clean frames" in proc.stdout and "videos" not in proc.stdout.splitlines()[0]
    result = json.loads((run_dir / "eval" / "step400_eval_s10000.json").read_text())
    assert result["mean"] == pytest.approx(logged[400]["eval/return"], abs=1e-4)
    assert result["std"] == pytest.approx(logged[400]["eval/return_std"], abs=1e-4)
