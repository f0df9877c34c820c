"""``rnrdp-client compare REPORT [REPORT ...] [--png PATH]``: reports side by side."""

from __future__ import annotations

import argparse

from rnrdp_sim.cli.common import EXIT_USAGE, err

HELP = "print reports (or run folders) side by side"


def add_png(p: argparse.ArgumentParser) -> None:
    p.add_argument("--png", default=None, metavar="PATH",
                   help="also plot to PATH, one row per task: success (%%, 95%% CI, episodes per bar), "
                        "deadline misses (%%) and latency p50/p99 against the deadline")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("reports", nargs="+", metavar="REPORT", help="a report.json, or the run folder holding one")
    add_png(p)


def run(args) -> int:
    from rnrdp_sim.report import compare

    try:
        print(compare(args.reports, png=args.png))
        if args.png:
            print(f"plot: {args.png}")
    except (OSError, ValueError, KeyError) as e:
        err(f"cannot compare: {e}")
        return EXIT_USAGE
    return 0
