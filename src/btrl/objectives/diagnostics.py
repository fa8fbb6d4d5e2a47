"""Collapse diagnostics for a batch of representations: effective rank, dead dimensions, redundancy."""

from __future__ import annotations

import torch
from torch import Tensor


@torch.no_grad()
def collapse_metrics(x: Tensor, prefix: str, max_samples: int = 1024, abs_tol: float = 1e-3,
                     rel_tol: float = 1e-2) -> dict[str, Tensor]:
    """Metrics of x (N, D) as 0-dim tensors under `prefix/`: effective_rank, dead_dims, mean_abs_corr."""
    assert x.dim() == 2, x.shape
    n, d = x.shape
    if n > max_samples:
        # A strided subsample: deterministic, and it leaves the global RNG (hence training) untouched.
        x = x[:: -(-n // max_samples)]
    x = x.float()
    x = x - x.mean(0)
    # Effective rank (Roy & Vetterli 2007): exp of the entropy of the normalised singular values.
    s = torch.linalg.svdvals(x)
    p = s / s.sum().clamp_min(1e-12)
    effective_rank = torch.exp(-torch.special.xlogy(p, p).sum())
    std = x.std(0, unbiased=False)  # (D,)
    dead = std < torch.clamp(rel_tol * std.max(), min=abs_tol)
    z = x / std.clamp_min(1e-8)
    corr = (z.T @ z) / x.shape[0]  # (D, D)
    off = corr.abs().sum() - corr.diagonal().abs().sum()
    mean_abs_corr = off / max(d * (d - 1), 1)
    return {f"{prefix}/effective_rank": effective_rank, f"{prefix}/dead_dims": dead.sum().float(),
            f"{prefix}/mean_abs_corr": mean_abs_corr}
