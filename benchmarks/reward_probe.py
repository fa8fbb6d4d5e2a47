"""Can the world model learn the reward from this replay? A diagnostic for the learn check (issue #4).

Trains a fresh world model (conf/model/<size>, conf/objective/<objective>, `--model` settings) per objective on
the episodes of a run and prints, every `--every` updates, the reward head's mean absolute error on the training
batch and on fixed batches from held-out episodes (every `--held-out-every`-th episode, never trained on) next
to the error of predicting each batch's mean: while the two are equal, the reward head has learned nothing and
the actor is optimising a flat reward model. The last column is the
batch's mean KL(posterior || prior); the KL term only has a gradient on batches where it exceeds the free nats
(`--free-nats`). The summary gives, per objective, the first update whose held-out error is below
`--threshold` (0.8) x the batch mean's ("learned at"), or "never".

  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes
  python benchmarks/reward_probe.py <run>/episodes --objectives none dreamer btrl btrl_r2 cvrl tpc --json out.json
  python benchmarks/reward_probe.py <run>/episodes --objectives dreamer --model kl_balance=0.8
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --batch 32 --length 16 --reward-only
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --head embed   # skip the RSSM
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --scale objective=0 --free-nats 10
  python benchmarks/reward_probe.py runs/learn_check/btrl/episodes --grad-norms   # which term pulls hardest
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_model import CONF, build  # noqa: E402

from btrl.replay import EpisodeReplay  # noqa: E402
from btrl.networks import MLP  # noqa: E402


def grad_norms(wm: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, float]:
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


OBJECTIVES = sorted(f.stem for f in (CONF / "objective").glob("*.yaml"))


def parse_value(text: str) -> object:
    """A `--model KEY=VALUE` value as YAML reads it (numbers, booleans, strings)."""
    return yaml.safe_load(text) if text else text


def held_out_mae(wm: torch.nn.Module, head: torch.nn.Module | None,
                 batches: list[dict[str, torch.Tensor]]) -> tuple[float, float]:
    """(reward head's MAE, MAE of predicting each batch's own mean reward) over fixed held-out batches."""
    errors, baselines = [], []
    with torch.no_grad():
        for batch in batches:
            reward = batch["reward"]  # (B, T)
            if head is not None:
                pred = head(wm.encode(batch["obs"])).squeeze(-1)  # (B, T)
            else:
                _, _, post = wm.loss(batch)
                pred = wm.reward(post.feat)  # (B, T)
            errors.append((pred - reward).abs().mean().item())
            baselines.append((reward - reward.mean()).abs().mean().item())
    return sum(errors) / len(errors), sum(baselines) / len(baselines)


def configured_model(objective: str, args: argparse.Namespace, action_dim: int, image: int) -> torch.nn.Module:
    """A fresh world model with `objective`, the --model settings, --reward-scale, --free-nats and --scale."""
    torch.manual_seed(args.seed)
    wm = build(args.size, objective, action_dim, image, args.model)
    if args.reward_scale is not None:
        wm.scales["reward"] = args.reward_scale
    if args.free_nats is not None:
        wm.free_nats = args.free_nats
    for item in args.scale:
        term, value = item.split("=")
        if term not in wm.scales:
            raise SystemExit(f"--scale: no loss term {term!r}; terms: {sorted(wm.scales)}")
        wm.scales[term] = float(value)
    return wm


def probe_objective(objective: str, replay: EpisodeReplay, eval_batches: list[dict[str, torch.Tensor]],
                    args: argparse.Namespace, action_dim: int, image: int) -> dict:
    """Train a fresh world model with `objective` on the replay; the held-out reward error every --every updates.

    `learned_at` is the first update whose held-out MAE is below --threshold x the batch-mean predictor's
    (None if it never is within --updates): until then the actor of a run with this objective optimises a
    reward model that knows no more than the mean.
    """
    replay.reseed(args.seed)  # every objective trains on the same batches
    wm = configured_model(objective, args, action_dim, image)
    head = MLP(wm.encoder.out_dim, 1, 200, 2) if args.head == "embed" else None
    params = list(wm.parameters()) + (list(head.parameters()) if head is not None else [])
    optimizer = torch.optim.Adam(params, lr=6e-4, eps=1e-7)
    print(f"\n{objective}/{args.size}, batch {args.batch} x {args.length}, head {args.head}"
          + (", reward loss only" if args.reward_only else f", scales {wm.scales}")
          + (f", model {args.model}" if args.model else ""))
    print(f"{'update':>7} {'s':>6} {'train MAE':>10} {'held-out MAE':>13} {'batch-mean MAE':>15} {'ratio':>6} "
          f"{'KL':>6}")
    history, learned_at, start = [], None, time.perf_counter()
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
        if update % args.every == 0:  # before this update's step: update 0 is the fresh model
            mae, baseline = held_out_mae(wm, head, eval_batches)
            ratio = mae / max(baseline, 1e-8)
            if learned_at is None and ratio < args.threshold:
                learned_at = update
            history.append({"update": update, "seconds": time.perf_counter() - start, "held_out_mae": mae,
                            "batch_mean_mae": baseline, "ratio": ratio, "kl": kl,
                            "train_mae": (pred.detach() - reward).abs().mean().item()})
            h = history[-1]
            print(f"{update:>7} {h['seconds']:>6.0f} {h['train_mae']:>10.3f} {mae:>13.3f} {baseline:>15.3f} "
                  f"{ratio:>6.2f} {kl:>6.2f}", flush=True)
        if update == args.updates:
            break
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 100.0)
        optimizer.step()
    return {"objective": objective, "learned_at": learned_at, "final_ratio": history[-1]["ratio"],
            "best_ratio": min(h["ratio"] for h in history), "seconds": time.perf_counter() - start,
            "history": history}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("episodes", type=Path, help="a run's episodes/ folder")
    parser.add_argument("--objectives", nargs="+", default=["btrl"], choices=OBJECTIVES,
                        help="conf/objective names, each trained from scratch on the same batches")
    parser.add_argument("--size", default="small")
    parser.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                        help="a conf/model setting, e.g. --model kl_balance=0.8 --model free_nats_mode=dim")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--length", type=int, default=32)
    parser.add_argument("--updates", type=int, default=400)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--eval-batches", type=int, default=4,
                        help="held-out batches (drawn once, the same for every objective) the error is read on")
    parser.add_argument("--held-out-every", type=int, default=5, metavar="K",
                        help="every K-th episode (or the newest, with fewer than K) is held out: the eval batches "
                             "come from those, training from the others")
    parser.add_argument("--threshold", type=float, default=0.8,
                        help="learned = held-out MAE below this fraction of the batch-mean predictor's")
    parser.add_argument("--head", default="posterior", choices=["posterior", "embed"],
                        help="the world model's own reward head on posterior features, or a new one on the embedding")
    parser.add_argument("--reward-only", action="store_true", help="train on the reward loss alone (no objective, KL)")
    parser.add_argument("--reward-scale", type=float, default=None, help="model.reward_scale (default: the config's)")
    parser.add_argument("--scale", action="append", default=[], metavar="TERM=X",
                        help="set a world-model loss scale, e.g. --scale kl=0 --scale objective=0")
    parser.add_argument("--free-nats", type=float, default=None, help="model.free_nats (default: the config's)")
    parser.add_argument("--grad-norms", action="store_true",
                        help="print each loss term's gradient norm on the encoder + RSSM for 5 batches, then stop")
    parser.add_argument("--json", type=Path, default=None, help="write the summary and every history here")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        args.model = {k: parse_value(v) for k, v in (item.split("=", 1) for item in args.model)}
    except ValueError:
        parser.error("--model takes KEY=VALUE")

    if args.held_out_every < 2:
        parser.error("--held-out-every must be at least 2 (one episode in K held out)")
    torch.set_num_threads(args.threads)
    replay = EpisodeReplay(args.episodes, capacity_frames=10**9, seed=args.seed)
    indices = replay.episode_indices()
    if len(indices) < 2:
        parser.error(f"{args.episodes} holds {len(indices)} episode(s): at least 2 are needed, one to hold out")
    # Held out by position, spread over the run (early and late policies alike), the same for every objective.
    held_out = set(indices[args.held_out_every - 1::args.held_out_every] or indices[-1:])
    if replay.load(select=lambda i: i not in held_out) == 0:
        parser.error(f"no readable training episodes in {args.episodes}")
    held_out_replay = EpisodeReplay(args.episodes, capacity_frames=10**9, seed=args.seed + 1000)
    if held_out_replay.load(select=held_out.__contains__) == 0:
        parser.error(f"no readable held-out episodes in {args.episodes}")
    for name, part in (("training", replay), ("held-out", held_out_replay)):
        if not part.has_sequences(args.length):
            parser.error(f"no {name} episode in {args.episodes} is {args.length} steps long (--length)")
    sample = replay.sample(1, 1)
    action_dim, image = int(sample["action"].shape[-1]), int(sample["obs"].shape[-2])
    print(f"training: {replay}\nheld out (every {args.held_out_every}th episode): {held_out_replay}")
    if args.grad_norms:
        for objective in args.objectives:
            wm = configured_model(objective, args, action_dim, image)
            print(f"{objective}/{args.size}, batch {args.batch} x {args.length}, scales {wm.scales}")
            print("gradient norm on encoder + RSSM parameters of each scaled loss term, fresh model:")
            for _ in range(5):
                batch = {k: torch.as_tensor(v) for k, v in replay.sample(args.batch, args.length).items()}
                print("  " + "  ".join(f"{k} {v:.3g}" for k, v in grad_norms(wm, batch).items()))
        return []
    # Drawn once from the held-out episodes, the same for every objective.
    eval_batches = [{k: torch.as_tensor(v) for k, v in held_out_replay.sample(args.batch, args.length).items()}
                    for _ in range(args.eval_batches)]
    results = [probe_objective(objective, replay, eval_batches, args, action_dim, image)
               for objective in args.objectives]
    print(f"\nreward head on {args.eval_batches} held-out batches; learned = MAE < {args.threshold} x the "
          f"batch-mean predictor's ({args.updates} updates, {args.episodes})")
    print(f"{'objective':>10} {'learned at':>11} {'best ratio':>11} {'final ratio':>12} {'s':>6}")
    for r in results:
        learned = "never" if r["learned_at"] is None else str(r["learned_at"])
        print(f"{r['objective']:>10} {learned:>11} {r['best_ratio']:>11.2f} {r['final_ratio']:>12.2f} "
              f"{r['seconds']:>6.0f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        args.json.write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    return results


if __name__ == "__main__":
    main()
