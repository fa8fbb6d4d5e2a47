"""`btrl-plot PATH [PATH...] [--out DIR] [--reference] [--n-boot N]`: load runs, write every figure, print
the PNG paths.

Figures go to `<first PATH>/figures` unless --out says otherwise; notes (runs without evaluations, panels
without a published curve) are one line each on stderr.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from btrl.analysis.plots import save_all
from btrl.analysis.runs import load_runs
from btrl.analysis.stats import N_BOOT


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `btrl-plot` console script; returns the exit status."""
    parser = argparse.ArgumentParser(prog="btrl-plot", description=__doc__.split(":", 1)[1].split("\n\n")[0].strip())
    parser.add_argument("paths", nargs="+", metavar="PATH",
                        help="run directory, multirun folder, or a folder holding several")
    parser.add_argument("--out", default=None, metavar="DIR", help="output folder (default: <first PATH>/figures)")
    parser.add_argument("--reference", action="store_true", help="overlay published curves (dashed)")
    parser.add_argument("--dpi", type=int, default=120)
    parser.add_argument("--n-boot", type=_positive_int, default=N_BOOT, metavar="N",
                        help=f"bootstrap samples per band and interval (default {N_BOOT}; fewer for a quick look)")
    args = parser.parse_args(argv)
    first = Path(args.paths[0])
    out = Path(args.out) if args.out else (first.parent if first.is_file() else first) / "figures"
    try:
        with warnings.catch_warnings(record=True) as notes:
            warnings.simplefilter("always")
            df = load_runs(args.paths)
            paths = save_all(df, out, reference=args.reference, dpi=args.dpi, n_boot=args.n_boot)
    except ValueError as e:  # ConfigError and other bad-input errors: one line, non-zero exit
        print(f"btrl-plot: error: {e}", file=sys.stderr)
        return 1
    seen = set()
    for note in notes:
        text = str(note.message)
        if issubclass(note.category, UserWarning) and text not in seen:
            seen.add(text)
            print(f"btrl-plot: note: {text}", file=sys.stderr)
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
