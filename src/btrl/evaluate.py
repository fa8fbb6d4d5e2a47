"""`btrl-eval RUN`: play a trained run's actor (its mode, or `--policy sample`) for N episodes, without training.

Prints the return as mean ± std, writes `<run>/eval/step<N>_<split>_s<seed>.json` (every return, the
checkpoint's env step, split and seed) and each episode as an .mp4 next to it (H.264; OpenCV's mp4v without PyAV).
`--split eval` (default) plays on the held-out eval videos, `--split train` on the training videos.
The run comes back through `btrl.restore.restore_run` (config + checkpoint), the same as `btrl-probe`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from btrl.errors import ConfigError
from btrl.rollout import eval_seed

VIDEO_FPS = 20  # as LogVideo's default


def evaluate_run(run_dir: str | Path, episodes: int = 10, split: str = "eval", seed: int | None = None,
                 video: bool = True, out: str | Path | None = None, device: str = "cpu",
                 policy: str | None = None) -> dict[str, Any]:
    """Play `episodes` episodes of a run's checkpoint; write the JSON (and .mp4s); return the JSON's dict.

    policy: the behaviour's evaluation policy, `mean` or `sample` (behaviours with an `eval_policy`, i.e.
    dreamer_v3); None keeps the run's own.
    """
    from btrl.behavior.dreamer_v3 import evaluating_with
    from btrl.loggers import write_mp4
    from btrl.restore import restore_run
    from btrl.rollout import play_episodes

    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    restored = restore_run(run_dir, device=device)
    seed = eval_seed(restored.cfg.seed) if seed is None else seed
    out_dir = Path(out) if out is not None else restored.run_dir / "eval"
    # Built with the seed the training's eval env had; play_episodes reseeds it anyway (and torch, in a fork).
    env = restored.make_env(split, seed)
    try:
        with evaluating_with(restored.agent.behavior, policy, "--policy") as policy_name:
            returns, frames = play_episodes(restored.agent, env, torch.device(device), episodes, seed,
                                            record=episodes if video else 0)
    finally:
        env.close()
    stem = f"step{restored.env_step}_{split}_s{seed}" + ("" if policy_name == "mean" else f"_{policy_name}")
    videos = [str(write_mp4(out_dir / f"{stem}_ep{i}.mp4", clip, VIDEO_FPS)) for i, clip in enumerate(frames)]
    background = str(restored.cfg.background.source)
    result = {"run": str(restored.run_dir), "env_step": restored.env_step, "split": split, "seed": seed,
              "background": background, "policy": policy_name, "episodes": episodes, "mean": float(np.mean(returns)),
              "std": float(np.std(returns)), "returns": returns, "videos": videos}
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{stem}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    result["json"] = str(path)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Console script `btrl-eval`; returns the exit status."""
    parser = argparse.ArgumentParser(prog="btrl-eval", description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    parser.add_argument("run", help="a run directory (with .hydra/ and checkpoints/)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to play (default 10)")
    parser.add_argument("--split", choices=("eval", "train"), default="eval",
                        help="background videos: the held-out eval ones (default) or the training ones")
    parser.add_argument("--seed", type=int, default=None,
                        help="env and torch seed (default: the run's seed + 10000, that of its training-time "
                             "evaluations: the same episodes, so the checkpoint's evaluation again)")
    parser.add_argument("--policy", choices=("mean", "sample"), default=None,
                        help="dreamer_v3 only: play the actor's mean or a policy sample (DreamerV3's evaluation); "
                             "default: the run's behavior.eval_policy")
    parser.add_argument("--no-video", dest="video", action="store_false", help="do not write .mp4 files")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (default: <run>/eval)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    args = parser.parse_args(argv)
    try:
        result = evaluate_run(args.run, episodes=args.episodes, split=args.split, seed=args.seed,
                              video=args.video, out=args.out, device=args.device, policy=args.policy)
    except ConfigError as error:
        print(f"btrl-eval: error: {error}", file=sys.stderr)
        return 2
    # A run without backgrounds has no videos to split: its episodes are on clean frames.
    where = ("clean frames (background none)" if result["background"] == "none"
             else f"the {result['split']} videos")
    print(f"btrl-eval: {result['run']} at env step {result['env_step']}, {result['episodes']} episode(s) on "
          f"{where} (seed {result['seed']}, {result['policy']} policy): "
          f"return {result['mean']:.1f} ± {result['std']:.1f}")
    print(result["json"])
    for path in result["videos"]:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
