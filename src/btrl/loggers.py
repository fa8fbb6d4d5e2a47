"""Loggers: TensorBoard (scalars, images, videos), a plain metrics.jsonl that the notebooks read, and
optionally Weights & Biases (`logger=wandb`, `pip install 'btrl[wandb]'`) with the same scalars, images, videos.

TensorBoard and jsonl are safe to resume: entries after the step a run resumes from are dropped, so a
restarted run never shows a step twice. W&B continues the same W&B run (its id is kept in the run directory).
"""

from __future__ import annotations

import io
import json
import math
import time
import uuid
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


def write_mp4(path: str | Path, video: np.ndarray, fps: int = 20) -> Path:
    """Write (T, H, W, 3) uint8 RGB frames as an .mp4, H.264 where PyAV's FFmpeg has it, else mp4v; returns the path.

    H.264 (yuv420p) is what browsers, VS Code and notebooks play; OpenCV's pip wheels cannot encode it, and their
    mp4v (MPEG-4 part 2) plays only in desktop players, so it is the fallback.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert video.ndim == 4 and video.shape[-1] == 3 and video.dtype == np.uint8, video.shape  # (T, H, W, 3)
    if _h264_available():
        _write_h264(path, video, fps)
    else:
        _write_mp4v(path, video, fps)
    return path


def _h264_available() -> bool:
    try:
        import av
    except ImportError:
        return False
    return "libx264" in av.codecs_available


def _write_h264(path: Path, video: np.ndarray, fps: int) -> None:
    import av

    # yuv420p halves the chroma resolution: H.264 needs even sides, so an odd row or column is repeated.
    t, h, w, _ = video.shape
    video = np.pad(video, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    with av.open(str(path), "w", options={"movflags": "+faststart"}) as container:  # playable while loading
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = w + w % 2, h + h % 2, "yuv420p"
        # crf 18: near-lossless to the eye at 64 px, where the default's blocks are visible; still small files.
        stream.options = {"crf": "18", "preset": "veryfast"}
        for frame in video:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        container.mux(stream.encode())  # flush the encoder's delayed frames


def _write_mp4v(path: Path, video: np.ndarray, fps: int) -> None:
    import cv2

    t, h, w, _ = video.shape
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write {path}")
    try:
        for frame in video:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))  # OpenCV wants BGR
    finally:
        writer.release()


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


class WandbLogger:
    """Weights & Biases: the scalars, images and videos TensorBoard gets, against `env_step` as the x axis.

    The W&B run's files live under `<run>/wandb`; its id is kept in `<run>/wandb_id`, so a resumed btrl run
    continues the same W&B run. `mode`: "online", "offline" (no network; `wandb sync` uploads later) or
    "disabled"; None leaves it to wandb (WANDB_MODE, then online).
    """

    def __init__(self, run_dir: str | Path, config: Mapping | None = None, project: str = "btrl",
                 entity: str | None = None, group: str | None = None, name: str | None = None,
                 tags: list[str] | tuple[str, ...] = (), mode: str | None = None):
        import wandb

        run_dir = Path(run_dir)
        id_file = run_dir / "wandb_id"
        run_id = id_file.read_text().strip() if id_file.is_file() else uuid.uuid4().hex[:8]
        id_file.write_text(run_id + "\n")
        self.wandb = wandb
        self.run = wandb.init(project=project, entity=entity, group=group, name=name or run_dir.name,
                              tags=list(tags), mode=mode, dir=str(run_dir), id=run_id, resume="allow",
                              config=dict(config or {}), reinit="create_new")
        # Env steps on the x axis; wandb's own step only counts calls (a resumed run repeats env steps).
        self.run.define_metric("env_step")
        self.run.define_metric("*", step_metric="env_step")

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        self.run.log({**{k: float(v) for k, v in scalars.items()}, "env_step": int(step)})

    def log_image(self, tag: str, image: np.ndarray, step: int) -> None:
        """image: (H, W, 3) uint8."""
        self.run.log({tag: self.wandb.Image(image), "env_step": int(step)})

    def log_video(self, tag: str, video: np.ndarray, step: int, fps: int = 20) -> None:
        """video: (T, H, W, 3) uint8, as the same animated GIF TensorBoard gets (no moviepy needed)."""
        gif = io.BytesIO(_gif_bytes(video, fps))
        self.run.log({tag: self.wandb.Video(gif, fps=fps, format="gif"), "env_step": int(step)})

    def close(self) -> None:
        self.run.finish()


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
