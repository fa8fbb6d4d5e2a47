"""Can the world model learn the reward from this replay? A diagnostic for the learn check (issue #4).

Trains a fresh world model (conf/model/<size>, conf/objective/<objective>) on the episodes of a run and prints,
every `--every` updates, the reward head's mean absolute error on the training batch next to the error of
predicting the batch mean: while the two are equal, the reward head has learned nothing and the actor is
optimising a flat reward model.

  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --batch 32 --length 16 --reward-only
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --head embed   # skip the RSSM
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_all import build_agent  # noqa: E402

from btrl.replay import EpisodeReplay  # noqa: E402
from btrl.world_model.networks import MLP  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("episodes", type=Path, help="a run's episodes/ folder")
    parser.add_argument("--objective", default="btrl", choices=["btrl", "cvrl", "dreamer"])
    parser.add_argument("--size", default="small")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--length", type=int, default=32)
    parser.add_argument("--updates", type=int, default=400)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--head", default="posterior", choices=["posterior", "embed"],
                        help="the world model's own reward head on posterior features, or a new one on the embedding")
    parser.add_argument("--reward-only", action="store_true", help="train on the reward loss alone (no objective, KL)")
    parser.add_argument("--reward-scale", type=float, default=None, help="model.reward_scale (default: the config's)")
    parser.add_argument("--scale", action="append", default=[], metavar="TERM=X",
                        help="set a world-model loss scale, e.g. --scale kl=0 --scale objective=0")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    replay = EpisodeReplay(args.episodes, capacity_frames=10**9, seed=args.seed)
    replay.load()
    action_dim = int(replay.sample(1, 1)["action"].shape[-1])
    wm = build_agent(args.objective, args.size, 64, action_dim).world_model
    if args.reward_scale is not None:
        wm.scales["reward"] = args.reward_scale
    for item in args.scale:
        term, value = item.split("=")
        if term not in wm.scales:
            parser.error(f"--scale: no loss term {term!r}; terms: {sorted(wm.scales)}")
        wm.scales[term] = float(value)
    head = MLP(wm.encoder.out_dim, 1, 200, 2) if args.head == "embed" else None
    params = list(wm.parameters()) + (list(head.parameters()) if head is not None else [])
    optimizer = torch.optim.Adam(params, lr=6e-4, eps=1e-7)
    print(f"{replay}; {args.objective}/{args.size}, batch {args.batch} x {args.length}, head {args.head}"
          + (", reward loss only" if args.reward_only else f", scales {wm.scales}"))
    print(f"{'update':>7} {'s':>6} {'reward MAE':>11} {'batch-mean MAE':>15}")
    start = time.perf_counter()
    for update in range(args.updates + 1):
        batch = {k: torch.as_tensor(v) for k, v in replay.sample(args.batch, args.length).items()}
        reward = batch["reward"]  # (B, T)
        if head is not None:
            pred = head(wm.encode(batch["obs"])).squeeze(-1)  # (B, T)
            loss = 0.5 * (pred - reward).pow(2).mean()
        else:
            model_loss, metrics, post = wm.loss(batch)
            pred = wm.reward(post.feat)  # (B, T)
            loss = 0.5 * (pred - reward).pow(2).mean() if args.reward_only else model_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 100.0)
        optimizer.step()
        if update % args.every == 0:
            mae = (pred.detach() - reward).abs().mean().item()
            baseline = (reward - reward.mean()).abs().mean().item()
            print(f"{update:>7} {time.perf_counter() - start:>6.0f} {mae:>11.3f} {baseline:>15.3f}", flush=True)


if __name__ == "__main__":
    main()
