"""Prints the shipped checkpoints' results table (docs/results/) from rnrdp-client reports, and plots it.

    .venv/bin/python bench/results_table.py runs/eval [--png runs/eval/results.png]

One row per ``*/report.json`` under the folder: task, model, mode, success rate with its
95% Wilson interval, latency p50 / p99, NFEs per action, deadline-miss rate, episodes.
The PNG (default ``results.png`` in the folder) shows success and deadline misses side by
side, one panel row per task.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rnrdp_sim.plots import plot_success_bars
from rnrdp_sim.report import load_reports, mode_label, summary_entries


def row(rep: dict) -> dict:
    lo, hi = rep["success_ci95"]
    return {
        "task": rep["env"]["name"],
        "model": rep["model"]["name"],
        "mode": mode_label(rep),
        "success": f"{100 * rep['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]",
        "p50": f"{rep['latency_ms']['p50']:.1f}",
        "p99": f"{rep['latency_ms']['p99']:.1f}",
        "nfe": f"{rep['nfe_per_action']:.2f}",
        "miss": f"{100 * rep['deadline_miss_rate']:.1f}%",
        "episodes": str(rep["settings"]["episodes"]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", nargs="?", default="runs/eval")
    ap.add_argument("--png", default=None, help="plot path (default ROOT/results.png)")
    args = ap.parse_args(argv)
    root = Path(args.root)
    reports = load_reports(sorted(root.glob("*/report.json")))
    if not reports:
        raise SystemExit(f"no */report.json under {root}")
    head = ["task", "model", "mode", "success (95% CI)", "latency p50 ms", "p99 ms", "NFE/action", "deadline miss", "episodes"]
    keys = ["task", "model", "mode", "success", "p50", "p99", "nfe", "miss", "episodes"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for _, rep in reports:
        r = row(rep)
        print("| " + " | ".join(r[k] for k in keys) + " |")
    png = Path(args.png) if args.png else root / "results.png"
    plot_success_bars(summary_entries(reports), png, title=f"{root}: success and deadline misses")
    print(f"\nplot: {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
