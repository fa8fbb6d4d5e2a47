"""LogVideo's open-loop video: its own length, not the training windows', when the episodes are long enough."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from btrl.callbacks import LogVideo
from btrl.errors import ConfigError
from btrl.replay import EpisodeReplay
from btrl.world_model import WorldModel
from test_world_model import OBJECTIVES, TINY


def episode(frames: int, size: int = 32, action_dim: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    is_first = np.zeros(frames, bool)
    is_first[0] = True
    return {"obs": rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8),
            "action": rng.uniform(-1, 1, (frames, action_dim)).astype(np.float32),
            "reward": rng.random(frames).astype(np.float32), "is_first": is_first,
            "is_terminal": np.zeros(frames, bool)}


class VideoSink:
    """The one logger method LogVideo calls; keeps what it was given."""

    def __init__(self) -> None:
        self.videos: dict[str, np.ndarray] = {}

    def log_video(self, tag: str, frames: np.ndarray, step: int, fps: int) -> None:
        self.videos[tag] = frames


def trainer_with(tmp_path: Path, frames: int, batch_length: int = 8) -> SimpleNamespace:
    replay = EpisodeReplay(tmp_path / "episodes", seed=0)
    for seed in range(2):
        replay.add_episode(episode(frames, seed=seed))
    torch.manual_seed(0)
    model = WorldModel((32, 32, 3), 2, OBJECTIVES["dreamer"], **TINY)
    return SimpleNamespace(replay=replay, batch_length=batch_length, env_step=1000, last_eval_frames=None,
                           loggers=VideoSink(), agent=SimpleNamespace(world_model=model),
                           _batch_to_device=lambda batch: {k: torch.as_tensor(v) for k, v in batch.items()})


def test_open_loop_video_has_its_own_length(tmp_path: Path) -> None:
    trainer = trainer_with(tmp_path, frames=40, batch_length=8)
    LogVideo(context=5, samples=2, length=30).log(trainer)
    video = trainer.loggers.videos["world_model/open_loop"]  # (T, 2·H, 3W, 3): samples stacked, truth|model|error
    assert video.shape == (30, 2 * 32, 3 * 32, 3) and video.dtype == np.uint8


def test_open_loop_video_falls_back_to_training_windows_on_short_episodes(tmp_path: Path) -> None:
    trainer = trainer_with(tmp_path, frames=20, batch_length=8)
    LogVideo(context=5, samples=2, length=50).log(trainer)
    assert trainer.loggers.videos["world_model/open_loop"].shape[0] == 8


@pytest.mark.parametrize("bad", [0, -3, 2.5])
def test_length_must_be_a_positive_integer(bad) -> None:
    with pytest.raises(ConfigError, match="log_video.length"):
        LogVideo(length=bad)


def test_mp4s_are_h264_that_read_back_as_written(tmp_path: Path) -> None:
    import av
    import cv2

    from btrl.loggers import write_mp4

    video = np.zeros((12, 33, 40, 3), np.uint8)  # an odd height: H.264's 4:2:0 needs even sides
    video[:, :, :20] = (200, 40, 10)
    path = write_mp4(tmp_path / "clip.mp4", video, fps=10)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    assert len(frames) == 12 and frames[0].shape == (34, 40, 3)  # the odd row repeated
    assert np.abs(frames[5][:33].astype(int) - video[5]).mean() < 4  # crf 18: close to the frames written
    capture = cv2.VideoCapture(str(path))  # OpenCV reads it too (btrl's background loader, the tests)
    assert int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") in (b"h264", b"avc1")
    capture.release()


def test_mp4s_fall_back_to_opencvs_mp4v_without_an_h264_encoder(tmp_path: Path, monkeypatch) -> None:
    import cv2

    from btrl import loggers

    monkeypatch.setattr(loggers, "_h264_available", lambda: False)
    path = loggers.write_mp4(tmp_path / "clip.mp4", np.full((5, 32, 32, 3), 128, np.uint8), fps=10)
    capture = cv2.VideoCapture(str(path))
    assert int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").lower() in (b"fmp4", b"mp4v")
    capture.release()
