"""Prints the README's results table from rnrdp-client reports.

    .venv/bin/python bench/results_table.py runs/eval        # every */report.json under it

One row per report: task, model, mode, success rate with its 95% Wilson interval, latency
p50 / p99, NFEs per action, deadline-miss rate, episodes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def rows(root: Path) -> list[dict]:
    out = []
    for p in sorted(root.glob("*/report.json")):
        r = json.loads(p.read_text())
        lo, hi = r["success_ci95"]
        out.append(
            {
                "task": r["env"]["name"],
                "model": r["model"]["name"],
                "mode": "real-time" if r["settings"]["realtime"] else "lock-step",
                "success": f"{100 * r['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]",
                "p50": f"{r['latency_ms']['p50']:.1f}",
                "p99": f"{r['latency_ms']['p99']:.1f}",
                "nfe": f"{r['nfe_per_action']:.2f}",
                "miss": f"{100 * r['deadline_miss_rate']:.1f}%",
                "episodes": str(r["settings"]["episodes"]),
                "rate": f"{r['settings']['rates_hz'][0]:.0f} Hz",
            }
        )
    return out


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/eval")
    table = rows(root)
    if not table:
        raise SystemExit(f"no */report.json under {root}")
    head = ["task", "model", "mode", "success (95% CI)", "latency p50 ms", "p99 ms", "NFE/action", "deadline miss", "episodes"]
    keys = ["task", "model", "mode", "success", "p50", "p99", "nfe", "miss", "episodes"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in table:
        print("| " + " | ".join(r[k] for k in keys) + " |")


if __name__ == "__main__":
    main()
