"""Shared by the benchmark scripts: timing with repeats, a printed table, rows merged into results/speed.json."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from collections.abc import Callable

RESULTS = Path(__file__).resolve().parents[1] / "results" / "speed.json"
# A benchmark measures the checkout it lives in: this checkout's src goes first on sys.path (spawned workers
# inherit sys.path), ahead of an editable install or a PYTHONPATH that names another checkout — a long run
# started from a frozen worktree must not pick up main's code as main moves on.
SRC = Path(__file__).resolve().parents[1] / "src"
if sys.path[:1] != [str(SRC)]:
    sys.path.insert(0, str(SRC))


def time_repeats(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
    """Seconds per call of `fn` for each of `repeats` timed calls, after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def row(name: str, samples: list[float], unit: str, baseline: str | None = None,
        baseline_samples: list[float] | None = None, higher_is_better: bool = False) -> dict:
    """One results row: median of `samples`, and its ratio to the median of `baseline_samples`.

    The ratio is always value / baseline, so for times < 1 means faster and for rates > 1 means faster.
    min/max are kept so a reader can see the spread over repeats.
    """
    median = statistics.median(samples)
    out = {"name": name, "median": median, "min": min(samples), "max": max(samples), "unit": unit,
           "baseline": baseline, "ratio": None, "higher_is_better": higher_is_better, "n": len(samples)}
    if baseline_samples:
        out["ratio"] = median / statistics.median(baseline_samples)
        # Ratio spread from pairing each repeat with the baseline median: what the reader needs to judge noise.
        base = statistics.median(baseline_samples)
        out["ratio_min"] = min(samples) / base
        out["ratio_max"] = max(samples) / base
    return out


def print_table(rows: list[dict]) -> None:
    """Print rows as an aligned text table."""
    width = max([34, *(len(r["name"]) for r in rows)])
    print(f"{'name':{width}s} {'median':>12s} {'min':>10s} {'max':>10s} {'unit':>10s} {'ratio':>7s}  baseline")
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.3f}"
        print(f"{r['name']:{width}s} {r['median']:12.4g} {r['min']:10.4g} {r['max']:10.4g} {r['unit']:>10s} "
              f"{ratio:>7s}  {r['baseline'] or ''}")


def save_rows(rows: list[dict], path: Path = RESULTS) -> None:
    """Merge rows into the speed study's file by (name, machine): a newer row replaces an older one of the same
    name measured on the same machine; rows of other machines stay. A row without `machine` gets this CPU's."""
    from btrl.analysis import results

    rows = with_machine(rows)
    results.merge_rows(path.stem, rows, key=lambda r: (r["name"], r.get("machine")), directory=path.parent,
                       header={"schema": "results/README.md#speedjson", "machine": machine()})


def row_machine(device: str = "cpu") -> str:
    """A speed row's `machine`: the CPU's model name (btrl.precision.cpu_model), and the GPU's for a CUDA row."""
    from btrl.precision import cpu_model

    if str(device).startswith("cuda"):
        import torch

        return f"{cpu_model()}, {torch.cuda.get_device_name(torch.device(device))}"
    return cpu_model()


def with_machine(rows: list[dict], device: str = "cpu") -> list[dict]:
    """`rows`, each with a `machine` field (rows that have one keep it)."""
    for r in rows:
        r.setdefault("machine", row_machine(device))
    return rows


def machine() -> str:
    """The CPU's model name and the torch threads: what a speed row depends on."""
    import torch

    from btrl.precision import cpu_model

    return f"{cpu_model()}, {torch.get_num_threads()} torch threads"
