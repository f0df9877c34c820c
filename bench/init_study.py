"""The laddering-labels study's table and plot, from ``rnrdp-client eval --json`` results.

    .venv/bin/python bench/init_study.py runs/laddering [--png docs/results/laddering.png]

Reads ``TASK-INIT-sSEED.json`` files (``scripts/study-laddering.sh`` writes them), sums
the successes of each (task, init) over its seed blocks, and prints one markdown row per
task: the success rate with its 95% Wilson interval for ``ladder``, ``ladder-matched`` and
``noise``, and the episodes each counts.  The PNG shows the same as grouped bars.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
from pathlib import Path

from rnrdp_sim.metrics import wilson_interval

INITS = ("ladder", "ladder-matched", "noise")
NAME = re.compile(r"^(?P<task>.+?)-(?P<init>ladder-matched|ladder|noise)-s(?P<seed>\d+)\.json$")


def collect(folder: Path) -> dict[tuple[str, str], tuple[int, int]]:
    """``{(task, init): (successes, episodes)}`` summed over seed blocks."""
    out: dict[tuple[str, str], list[int]] = collections.defaultdict(lambda: [0, 0])
    for p in sorted(folder.glob("*.json")):
        m = NAME.match(p.name)
        if not m:
            continue
        d = json.loads(p.read_text())
        out[m["task"], m["init"]][0] += int(d["successes"])
        out[m["task"], m["init"]][1] += int(d["episodes"])
    return {k: (v[0], v[1]) for k, v in out.items()}


def cell(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] ({k}/{n})"


def table(res: dict[tuple[str, str], tuple[int, int]]) -> str:
    tasks = sorted({t for t, _ in res})
    lines = ["| task | " + " | ".join(INITS) + " |", "|---|" + "---|" * len(INITS)]
    for t in tasks:
        lines.append(f"| {t} | " + " | ".join(cell(*res[t, i]) if (t, i) in res else "-" for i in INITS) + " |")
    return "\n".join(lines)


def plot(res: dict[tuple[str, str], tuple[int, int]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for t, _ in res})
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(tasks), 3.4))
    width = 0.8 / len(INITS)
    for j, init in enumerate(INITS):
        xs, ys, err = [], [], [[], []]
        for i, t in enumerate(tasks):
            if (t, init) not in res:
                continue
            k, n = res[t, init]
            lo, hi = wilson_interval(k, n)
            xs.append(i + (j - 1) * width)
            ys.append(100 * k / n)
            err[0].append(100 * (k / n - lo))
            err[1].append(100 * (hi - k / n))
        ax.bar(xs, ys, width, yerr=err, capsize=3, label=init)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("lock-step success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("RNR-DP laddering labels (--init), 95% Wilson intervals", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=Path)
    p.add_argument("--png", type=Path, default=None)
    args = p.parse_args(argv)
    res = collect(args.folder)
    if not res:
        p.error(f"{args.folder}: no TASK-INIT-sSEED.json results")
    print(table(res))
    if args.png:
        plot(res, args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
