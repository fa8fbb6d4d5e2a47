"""`btrl-preview`: one PNG grid of observations; rows = tasks, columns = clean | natural train | eval."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np

from btrl.envs import TASKS, make_env

# (label, background, split) of each group of columns
COLUMNS = (("clean", "none", "train"), ("natural train", "builtin", "train"),
           ("natural eval", "builtin", "eval"))


def task_frames(task: str, background: str, split: str, size: int, frames: int, gap: int, seed: int) -> list:
    """`frames` observations, `gap` agent steps apart, under a fixed random action sequence."""
    env = make_env(task, background=background, split=split, seed=seed, size=size)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    while len(out) < frames:
        for _ in range(gap):
            obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append(obs)
    env.close()
    return out


def grid(tasks: tuple[str, ...], size: int, frames: int, gap: int, seed: int, scale: int) -> np.ndarray:
    """(rows, cols) of tiles as one RGB image with a header row of column names."""
    pad = 4
    rows = []
    for i, task in enumerate(tasks):
        groups = []
        for _, background, split in COLUMNS:
            tiles = task_frames(task, background, split, size, frames, gap, seed + i)  # a video per row
            groups.append(np.concatenate(tiles, axis=1))
            groups.append(np.full((size, pad, 3), 255, np.uint8))
        rows.append(np.concatenate(groups[:-1], axis=1))
    body = np.concatenate(rows, axis=0)
    body = cv2.resize(body, (body.shape[1] * scale, body.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    header = np.full((18, body.shape[1], 3), 255, np.uint8)
    width = (frames * size + pad) * scale
    for i, (name, _, _) in enumerate(COLUMNS):
        cv2.putText(header, name, (i * width + 4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return np.concatenate([header, body], axis=0)


def main(argv: list[str] | None = None) -> None:
    """Write the preview grid to --out."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/observations.png"))
    parser.add_argument("--size", type=int, default=64, help="render size of each observation")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--frames", type=int, default=3, help="frames per column group")
    parser.add_argument("--gap", type=int, default=15, help="agent steps between frames")
    parser.add_argument("--scale", type=int, default=2, help="nearest-neighbour upscaling of the image")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    image = grid(tuple(args.tasks), args.size, args.frames, args.gap, args.seed, args.scale)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise SystemExit(f"could not write {args.out}")
    print(f"wrote {args.out} ({image.shape[1]}x{image.shape[0]})")


if __name__ == "__main__":
    main()
