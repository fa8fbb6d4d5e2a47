"""How well does each background video hide the agent? Colour contrast between the agent and the footage behind it.

The natural-background env draws the agent over a video frame with the render's exact segmentation mask. Where
the video's colours are close to the agent's, the agent is hard to see at 64 px — for cartpole's orange cart and
one-pixel pole, brown and orange footage (coffee, chelsea, immunohistochemistry) nearly hides it. This script
renders clean frames of a task under random actions with their masks and, for every video of the background
source, measures per agent pixel the CIELAB colour difference ΔE*ab (CIE76; ≈ 2.3 is a just-noticeable
difference, < 10 reads as the same colour at a glance) between the agent and the video pixel it covers, with
the clean render's mean background colour as the reference row. Printed: mean ΔE and the share of agent pixels
under 10 ("hidden"), per video and split; --json writes the rows.

  python benchmarks/background_contrast.py                        # cartpole_swingup, builtin, 30 frames
  python benchmarks/background_contrast.py --tasks cheetah_run walker_run --json contrast.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402,F401  (this checkout's src first on sys.path)
import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HIDDEN_DELTA_E = 10.0  # ΔE*ab below this: the same colour at a glance


def lab(image: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> float CIELAB (L in 0..100, a and b about -128..127)."""
    flat = np.ascontiguousarray(image.reshape(-1, 1, 3), np.uint8)
    out = cv2.cvtColor(flat, cv2.COLOR_RGB2LAB).astype(np.float32).reshape(image.shape)
    out[..., 0] *= 100.0 / 255.0  # OpenCV's 8-bit Lab: L scaled to 0..255, a and b offset by 128
    out[..., 1:] -= 128.0
    return out


def agent_contrast(obs: np.ndarray, background_mask: np.ndarray, behind: np.ndarray) -> np.ndarray:
    """ΔE*ab of every agent pixel against what lies behind it: (N,) float.

    obs (H, W, 3) uint8 clean render, background_mask (H, W) bool (True: skybox and floor), behind (H, W, 3)
    uint8 the footage at the same pixels, or (3,) one colour.
    """
    agent = ~np.asarray(background_mask, bool)
    if obs.shape[:2] != agent.shape:
        raise ValueError(f"obs {obs.shape} and mask {agent.shape} disagree")
    behind = np.broadcast_to(np.asarray(behind, np.uint8), obs.shape)
    return np.linalg.norm(lab(obs[agent]) - lab(behind[agent]), axis=-1)


def summarize(deltas: list[np.ndarray]) -> dict:
    d = np.concatenate(deltas) if deltas else np.zeros(0)
    return {"mean_delta_e": float(d.mean()) if len(d) else None,
            "hidden_share": float((d < HIDDEN_DELTA_E).mean()) if len(d) else None, "agent_pixels": int(len(d))}


def task_rows(task: str, background: str, frames: int, size: int, seed: int) -> list[dict]:
    """Rows {task, video, split, mean_delta_e, hidden_share, agent_pixels}: the clean reference, then each video."""
    from btrl.envs.backgrounds import get_source, list_videos, load_frames
    from btrl.envs.dmc import DMCEnv

    env = DMCEnv(task, seed=seed, size=size, segmentation=True)
    rng = np.random.default_rng(seed)
    shots = []
    try:
        obs, _ = env.reset(seed=seed)
        while len(shots) < frames:
            shots.append((obs, env.background_mask.copy()))
            for _ in range(10):  # frames 10 agent steps apart, so the agent moves between them
                obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    finally:
        env.close()
    clean = [agent_contrast(o, m, np.median(o[m], 0).astype(np.uint8)) for o, m in shots]
    rows = [{"task": task, "video": "clean", "split": "-", **summarize(clean)}]
    source = get_source(background)
    for split in ("train", "eval"):
        for video in list_videos(background, split):
            footage = load_frames(source, video, split, size, False, 512)
            picks = rng.integers(len(footage), size=len(shots))  # a random frame of the video behind each shot
            deltas = [agent_contrast(o, m, footage[j]) for (o, m), j in zip(shots, picks)]
            rows.append({"task": task, "video": video, "split": split, **summarize(deltas)})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| task | video | split | mean ΔE*ab agent vs behind | agent pixels hidden (ΔE < 10) |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['video']} | {r['split']} | {r['mean_delta_e']:.1f} | "
                     f"{100 * r['hidden_share']:.0f}% |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["cartpole_swingup"])
    parser.add_argument("--background", default="builtin", help="builtin or a folder of videos")
    parser.add_argument("--frames", type=int, default=30, help="clean frames per task")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    rows = [row for task in args.tasks for row in task_rows(task, args.background, args.frames, args.size,
                                                              args.seed)]
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps({"frames": args.frames, "size": args.size, "seed": args.seed,
                                         "background": args.background, "rows": rows}, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    main()
