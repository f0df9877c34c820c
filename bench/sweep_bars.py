"""Success per model at one delay, pooled over blocks of seeds, as bars with 95% intervals:
reads the ``--json`` files of ``bench/delay_sweep.py`` runs::

    .venv/bin/python bench/sweep_bars.py --group "1 session=rt1.json+rt3.json" \\
        --group "4 sessions=rt9b.json" --delay 100 --png bars.png

Each ``--group LABEL=JSON[+JSON...]`` is one set of bars; its files are blocks of the same
models on different seeds (``--seed``), so a model's successes and episodes add up across
them (a model missing from a block is pooled over the blocks that have it).  Printed per
group and model: successes / episodes, the pooled rate with its Wilson interval, and the
deadline misses of each block.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rnrdp_sim.metrics import wilson_interval


def pool(paths: list[Path], delay: float) -> dict[str, dict]:
    """``{model: {"k", "n", "misses": [...]}}`` at ``delay`` ms over the sweep JSON ``paths``."""
    out: dict[str, dict] = {}
    tag = f".{delay:g}ms."
    for p in paths:
        flat = json.loads(p.read_text())
        for key, rate in flat.items():
            if tag not in key or not key.endswith(".success_rate"):
                continue
            model = key.split(tag)[0]
            n = int(flat[f"{model}{tag}episodes"])
            row = out.setdefault(model, {"k": 0, "n": 0, "misses": []})
            row["k"] += round(rate * n)
            row["n"] += n
            row["misses"].append(flat.get(f"{model}{tag}deadline_miss_rate"))
    return out


def parse_group(text: str) -> tuple[str, list[Path]]:
    label, sep, files = text.partition("=")
    if not sep or not label or not files:
        raise ValueError(f"--group takes LABEL=JSON[+JSON...], got {text!r}")
    paths = [Path(f) for f in files.split("+")]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise ValueError(f"--group {label!r}: no such file {', '.join(missing)}")
    return label, paths


def table(groups: dict[str, dict[str, dict]]) -> str:
    w = max(len("group"), *map(len, groups))
    lines = [f"{'group':<{w}} {'model':<12} {'success':>9} {'rate':>6} {'95% CI':>11}  deadlines missed per block"]
    for label, rows in groups.items():
        for model, r in rows.items():
            lo, hi = wilson_interval(r["k"], r["n"])
            miss = ", ".join("-" if m is None else f"{m:.1%}" for m in r["misses"])
            lines.append(f"{label:<{w}} {model:<12} {r['k']:>4}/{r['n']:<4} {r['k'] / r['n']:>6.1%} "
                         f"[{lo:.0%}, {hi:.0%}]  {miss}")
    return "\n".join(lines)


def plot(groups: dict[str, dict[str, dict]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(dict.fromkeys(m for rows in groups.values() for m in rows))
    width = 0.8 / max(1, len(groups))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(models)), 4.0), dpi=110)
    for g, (label, rows) in enumerate(groups.items()):
        xs, ys, err = [], [], [[], []]
        for i, m in enumerate(models):
            if m not in rows:
                continue
            r = rows[m]
            rate = r["k"] / r["n"]
            lo, hi = wilson_interval(r["k"], r["n"])
            xs.append(i + (g - (len(groups) - 1) / 2) * width)
            ys.append(100 * rate)
            err[0].append(100 * (rate - lo))
            err[1].append(100 * (hi - rate))
        bars = ax.bar(xs, ys, width, yerr=err, capsize=3, label=label)
        ax.bar_label(bars, labels=[f"{y:.3g}%" for y in ys], padding=2, fontsize=8)
    ax.set_xticks(range(len(models)), models)
    ax.set_ylabel("success (%), 95% Wilson interval")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--group", action="append", required=True, metavar="LABEL=JSON[+JSON...]")
    ap.add_argument("--delay", type=float, default=0.0, help="the delay point, ms (default 0)")
    ap.add_argument("--png", default=None)
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)
    try:
        groups = {label: pool(paths, args.delay) for label, paths in map(parse_group, args.group)}
    except ValueError as e:
        print(f"sweep_bars: {e}", file=sys.stderr)
        return 2
    empty = [label for label, rows in groups.items() if not rows]
    if empty:
        print(f"sweep_bars: no model at {args.delay:g} ms in group {empty[0]!r}", file=sys.stderr)
        return 2
    print(table(groups))
    if args.png:
        plot(groups, Path(args.png), args.title or f"success at {args.delay:g} ms of added delay")
        print(f"plot: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
