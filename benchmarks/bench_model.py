"""Seconds per world-model update (forward, backward, Adam step) for each objective and model size.

Rows `model/<size>/<objective>` carry the ratio to the Dreamer (reconstruction) objective of the same size;
the goal is CVRL and BTRL <= 0.35 x Dreamer. Run: `make bench-model` (a few minutes on two cores).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, row, save_rows, time_repeats

CONF = Path(__file__).resolve().parents[1] / "conf"
OBJECTIVES = ("dreamer", "cvrl", "btrl")


def _group_cfg(group: str, name: str) -> dict:
    """conf/<group>/<name>.yaml with its `defaults` in the same group (one level, as conf/model/ and
    conf/objective/ use them) merged in by hand."""
    cfg = OmegaConf.load(CONF / group / f"{name}.yaml")
    base = OmegaConf.create()
    for parent in cfg.pop("defaults", []):
        if parent != "_self_":
            base = OmegaConf.merge(base, OmegaConf.load(CONF / group / f"{parent}.yaml"))
    return OmegaConf.merge(base, cfg)


def build(size: str, objective: str, action_dim: int, image: int, model: dict | None = None) -> torch.nn.Module:
    """World model of conf/model/<size>.yaml (+ `model` settings) with conf/objective/<objective>.yaml, as the
    trainer builds it."""
    cfg = OmegaConf.create({"model": OmegaConf.merge(_group_cfg("model", size), model or {}),
                            "objective": _group_cfg("objective", objective)})
    return instantiate(cfg.model)(obs_shape=(image, image, 3), action_dim=action_dim,
                                  objective=instantiate(cfg.objective))


def fake_batch(batch: int, length: int, image: int, action_dim: int) -> dict[str, torch.Tensor]:
    """A replay-shaped batch of random pixels (the cost does not depend on the content)."""
    g = torch.Generator().manual_seed(0)
    is_first = torch.zeros(batch, length, dtype=torch.bool)
    is_first[:, 0] = True
    return {"obs": torch.randint(0, 256, (batch, length, image, image, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(batch, length, action_dim, generator=g) * 2 - 1,
            "reward": torch.rand(batch, length, generator=g), "is_first": is_first}


def make_update(model: torch.nn.Module, data: dict[str, torch.Tensor]) -> Callable[[], None]:
    """One training step as the trainer does it: forward, backward, Adam (Dreamer's lr and eps)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=6e-4, eps=1e-7)

    def update() -> None:
        optimizer.zero_grad(set_to_none=True)
        loss, _, _ = model.loss(data)
        loss.backward()
        optimizer.step()

    return update


def run(sizes: tuple[str, ...] = ("dreamer_v1", "small"), batch: int = 50, length: int = 50, image: int = 64,
        action_dim: int = 6, repeats: int = 3, warmup: int = 1, threads: int = 2) -> list[dict]:
    """Time one update per (size, objective); returns rows for results/speed.json."""
    torch.set_num_threads(threads)
    data = fake_batch(batch, length, image, action_dim)
    rows = []
    for size in sizes:
        updates = {}
        for objective in OBJECTIVES:
            torch.manual_seed(0)
            updates[objective] = make_update(build(size, objective, action_dim, image), data)
            time_repeats(updates[objective], 0, warmup)
        # Round-robin over the objectives, so a burst of load from other processes on the shared CPU hits
        # all of them alike instead of skewing one objective's ratio.
        times = {objective: [] for objective in OBJECTIVES}
        for _ in range(repeats):
            for objective, update in updates.items():
                times[objective] += time_repeats(update, 1, warmup=0)
        for objective in OBJECTIVES:
            baseline = None if objective == "dreamer" else "dreamer"
            rows.append(row(f"model/{size}/{objective}", times[objective], "s/update",
                            baseline=baseline and f"model/{size}/{baseline}",
                            baseline_samples=baseline and times[baseline]))
            print(f"  {rows[-1]['name']}: {rows[-1]['median']:.3f} s", file=sys.stderr, flush=True)
        del updates
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["dreamer_v1", "small"])
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--length", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-save", action="store_true", help="print only; leave results/speed.json alone")
    args = parser.parse_args()
    result = run(tuple(args.sizes), args.batch, args.length, repeats=args.repeats)
    print_table(result)
    if not args.no_save:
        save_rows(result)
