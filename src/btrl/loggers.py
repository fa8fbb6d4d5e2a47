"""Loggers: TensorBoard (scalars, images, videos) and a plain metrics.jsonl that the notebooks read.

Both are safe to resume: entries after the step a run resumes from are dropped, so a restarted run
never shows a step twice.
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from torch.utils.tensorboard import SummaryWriter

from btrl.utils.io import atomic_write_bytes


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


class JsonlLogger:
    """One JSON object per call: {"step": env_step, "time": seconds, tag: value, ...}, flushed at once."""

    def __init__(self, path: str | Path, resume_step: int | None = None):
        self.path = Path(path)
        self.start = time.time()
        if resume_step is not None and self.path.exists():
            self._truncate_after(resume_step)
        self.file = self.path.open("a", buffering=1)

    def _truncate_after(self, step: int) -> None:
        # A line written after the checkpoint would be written again by the resumed run.
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line)["step"] <= step:
                    kept.append(line)
            except (ValueError, KeyError, TypeError):
                continue  # a torn last line from a killed run
        # The same crash-safe write as episodes and checkpoints: a kill here leaves the old file whole.
        atomic_write_bytes(self.path, "".join(k + "\n" for k in kept).encode())
        if kept:
            self.start = time.time() - json.loads(kept[-1]).get("time", 0.0)

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        """Append one line."""
        entry = {"step": int(step), "time": round(time.time() - self.start, 3)}
        entry.update({k: _finite_or_none(float(v)) for k, v in scalars.items()})
        self.file.write(json.dumps(entry) + "\n")

    def log_image(self, tag: str, image: np.ndarray, step: int) -> None:
        """Images are TensorBoard's business."""

    def log_video(self, tag: str, video: np.ndarray, step: int, fps: int = 20) -> None:
        """Videos are TensorBoard's business."""

    def close(self) -> None:
        self.file.close()


def _gif_bytes(video: np.ndarray, fps: int) -> bytes:
    """Encode (T, H, W, 3) uint8 as an animated GIF (what TensorBoard shows as a video)."""
    from PIL import Image

    frames = [Image.fromarray(frame) for frame in video]
    buffer = io.BytesIO()
    frames[0].save(buffer, format="GIF", save_all=True, append_images=frames[1:],
                   duration=max(1, int(1000 / fps)), loop=0)
    return buffer.getvalue()


class TensorBoardLogger:
    """Scalars, images and videos under `<run>/tb`; `purge_step` hides events a resumed run repeats."""

    def __init__(self, log_dir: str | Path, resume_step: int | None = None):
        # purge_step makes TensorBoard discard events at or after that step from earlier files.
        purge = None if resume_step is None else resume_step + 1
        self.writer = SummaryWriter(str(log_dir), purge_step=purge, flush_secs=30)

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        for tag, value in scalars.items():
            self.writer.add_scalar(tag, float(value), step)

    def log_image(self, tag: str, image: np.ndarray, step: int) -> None:
        """image: (H, W, 3) uint8."""
        self.writer.add_image(tag, image, step, dataformats="HWC")

    def log_video(self, tag: str, video: np.ndarray, step: int, fps: int = 20) -> None:
        """video: (T, H, W, 3) uint8, stored as an animated GIF image summary (no moviepy needed)."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        t, h, w, c = video.shape
        image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=_gif_bytes(video, fps))
        self.writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class Loggers:
    """Fan-out to several loggers."""

    def __init__(self, loggers: list):
        self.loggers = loggers

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        for logger in self.loggers:
            logger.log_scalars(scalars, step)

    def log_image(self, tag: str, image: np.ndarray, step: int) -> None:
        for logger in self.loggers:
            logger.log_image(tag, image, step)

    def log_video(self, tag: str, video: np.ndarray, step: int, fps: int = 20) -> None:
        for logger in self.loggers:
            logger.log_video(tag, video, step, fps)

    def flush(self) -> None:
        for logger in self.loggers:
            getattr(logger, "flush", lambda: None)()

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()
