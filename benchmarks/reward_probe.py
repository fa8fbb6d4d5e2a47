"""Can the world model learn the reward from this replay? A diagnostic for the learn check (issue #4).

Trains a fresh world model (conf/model/<size>, conf/objective/<objective>) on the episodes of a run and prints,
every `--every` updates, the reward head's mean absolute error on the training batch next to the error of
predicting the batch mean: while the two are equal, the reward head has learned nothing and the actor is
optimising a flat reward model. The last column is the batch's mean KL(posterior || prior); the KL term
only has a gradient on batches where it exceeds the free nats (`--free-nats`).

  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --batch 32 --length 16 --reward-only
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --head embed   # skip the RSSM
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --scale objective=0 --free-nats 10
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --grad-norms   # which term pulls hardest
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
from btrl.networks import MLP  # noqa: E402


def grad_norms(wm, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    """Norm of each scaled loss term's gradient on the parameters the terms share (encoder and RSSM).

    The KL is taken without its free-nats clamp, i.e. what it pulls with on a batch where it exceeds them.
    """
    shared = list(wm.encoder.parameters()) + list(wm.rssm.parameters())
    obs = wm.preprocess(batch["obs"])  # (B, T, 3, H, W)
    embed = wm.encoder(obs)  # (B, T, E)
    post, prior = wm.rssm.observe(embed, batch["action"], batch["is_first"])
    terms = {"objective": wm.objective.loss(obs, embed, post, prior)[0],
             "reward": 0.5 * (batch["reward"] - wm.reward(post.feat)).pow(2).mean(),
             "kl (unclamped)": wm.rssm.kl_loss(post, prior, 0.0, wm.kl_balance, wm.free_nats_mode)[0]}
    scales = dict(wm.scales, **{"kl (unclamped)": wm.scales["kl"]})
    norms = {}
    for name, term in terms.items():
        grads = torch.autograd.grad(scales[name] * term, shared, retain_graph=True, allow_unused=True)
        norms[name] = float(torch.sqrt(sum(g.pow(2).sum() for g in grads if g is not None)))
    return norms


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
    parser.add_argument("--free-nats", type=float, default=None, help="model.free_nats (default: the config's)")
    parser.add_argument("--grad-norms", action="store_true",
                        help="print each loss term's gradient norm on the encoder + RSSM for 5 batches, then stop")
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
    if args.free_nats is not None:
        wm.free_nats = args.free_nats
    for item in args.scale:
        term, value = item.split("=")
        if term not in wm.scales:
            parser.error(f"--scale: no loss term {term!r}; terms: {sorted(wm.scales)}")
        wm.scales[term] = float(value)
    if args.grad_norms:
        print(f"{replay}; {args.objective}/{args.size}, batch {args.batch} x {args.length}, scales {wm.scales}")
        print("gradient norm on encoder + RSSM parameters of each scaled loss term, fresh model:")
        for _ in range(5):
            batch = {k: torch.as_tensor(v) for k, v in replay.sample(args.batch, args.length).items()}
            print("  " + "  ".join(f"{k} {v:.3g}" for k, v in grad_norms(wm, batch).items()))
        return
    head = MLP(wm.encoder.out_dim, 1, 200, 2) if args.head == "embed" else None
    params = list(wm.parameters()) + (list(head.parameters()) if head is not None else [])
    optimizer = torch.optim.Adam(params, lr=6e-4, eps=1e-7)
    print(f"{replay}; {args.objective}/{args.size}, batch {args.batch} x {args.length}, head {args.head}"
          + (", reward loss only" if args.reward_only else f", scales {wm.scales}"))
    print(f"{'update':>7} {'s':>6} {'reward MAE':>11} {'batch-mean MAE':>15} {'KL':>6}")
    start = time.perf_counter()
    for update in range(args.updates + 1):
        batch = {k: torch.as_tensor(v) for k, v in replay.sample(args.batch, args.length).items()}
        reward = batch["reward"]  # (B, T)
        kl = float("nan")
        if head is not None:
            pred = head(wm.encode(batch["obs"])).squeeze(-1)  # (B, T)
            loss = 0.5 * (pred - reward).pow(2).mean()
        else:
            model_loss, metrics, post = wm.loss(batch)
            pred, kl = wm.reward(post.feat), metrics["world_model/kl"].item()  # (B, T)
            loss = 0.5 * (pred - reward).pow(2).mean() if args.reward_only else model_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 100.0)
        optimizer.step()
        if update % args.every == 0:
            mae = (pred.detach() - reward).abs().mean().item()
            baseline = (reward - reward.mean()).abs().mean().item()
            seconds = time.perf_counter() - start
            print(f"{update:>7} {seconds:>6.0f} {mae:>11.3f} {baseline:>15.3f} {kl:>6.2f}", flush=True)


if __name__ == "__main__":
    main()
