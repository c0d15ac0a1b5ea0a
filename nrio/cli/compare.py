"""``nrio-compare DIR [DIR ...]``: the paper's tables and figures from run directories.

DIR is a multirun directory of ``nrio-train -m`` (``multirun/train/<date>``) or any run
directory; several may be given. Writes ``compare.md``, ``compare.csv`` and the PNGs
``ape_box.png``, ``trajectories.png`` and ``error_over_time.png`` into ``--out`` (default: the one
DIR given, else ./compare) and prints the tables. See docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nrio.evaluation.compare import compare, print_report


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="nrio-compare",
        description="Aggregate the metrics.json of run directories: mean ± std over seeds per "
        "variant, baselines, failed runs; Markdown + CSV tables and PNG plots.",
    )
    p.add_argument("dirs", nargs="+", type=Path, help="multirun or run directories")
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--split", default="test", help="split of the tables and plots (test)")
    p.add_argument(
        "--metrics",
        default="ape_xy_rmse,ape_xyz_rmse",
        help="comma-separated metric names (docs/data_format.md), default ape_xy_rmse,ape_xyz_rmse",
    )
    p.add_argument("--digits", type=int, default=3, help="decimals in the tables (3)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.add_argument("--quiet", action="store_true", help="do not print the tables")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = args.out or (args.dirs[0] if len(args.dirs) == 1 else Path("compare"))
    metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    if not metrics:
        print("nrio-compare: --metrics is empty", file=sys.stderr)
        return 2
    try:
        report = compare(
            args.dirs, out, args.split, metrics, plots=not args.no_plots, digits=args.digits
        )
    except FileNotFoundError as e:
        print(f"nrio-compare: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        print_report(report)
    bad = [r for r in report.runs if r.status != "ok"]
    print(
        f"{len(report.runs)} run(s), {len(bad)} failed or missing; "
        f"wrote {', '.join(str(p) for p in report.files.values())}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
