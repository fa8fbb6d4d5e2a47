"""`btrl-plot PATH [PATH...] --out DIR [--reference]`: load runs, write every figure, print the PNG paths."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from btrl.analysis.plots import save_all
from btrl.analysis.runs import load_runs


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `btrl-plot` console script; returns the exit status."""
    parser = argparse.ArgumentParser(prog="btrl-plot", description=__doc__.split(":", 1)[1].strip())
    parser.add_argument("paths", nargs="+", metavar="PATH",
                        help="run directory, multirun folder, or a folder holding several")
    parser.add_argument("--out", default="figures", metavar="DIR", help="output folder (default: figures)")
    parser.add_argument("--reference", action="store_true", help="overlay published curves (dashed)")
    parser.add_argument("--dpi", type=int, default=120)
    args = parser.parse_args(argv)
    try:
        df = load_runs(args.paths)
        paths = save_all(df, args.out, reference=args.reference, dpi=args.dpi)
    except ValueError as e:  # ConfigError and other bad-input errors: one line, non-zero exit
        print(f"btrl-plot: error: {e}", file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
