"""PNG plots made from a run's own per-step data (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_timeline(timeline: dict[str, list], path: str | Path, *, deadline_ms: float, title: str,
                  warmup_ms: float | None = None) -> dict[str, Any]:
    """Per-tick round trip of one episode; held ticks (no fresh action) marked at the bottom.

    Returns ``{"path", "points", "held"}``: ``points`` is the number of ticks plotted.
    """
    plt = _plt()
    t = np.asarray(timeline["t"], dtype=float)
    rtt = np.asarray([np.nan if v is None else v for v in timeline["rtt_ms"]], dtype=float)
    held = np.asarray(timeline.get("held", [False] * len(t)), dtype=bool)
    warm = np.asarray(timeline.get("warmup", [False] * len(t)), dtype=bool)
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    clock = ~warm
    ax.plot(t[clock], rtt[clock], lw=0.9, marker=".", ms=2.5, color="tab:blue", label="round trip")
    if warm.any() and np.isfinite(rtt[warm]).any():
        ax.scatter(t[warm], rtt[warm], color="tab:red", marker="v", zorder=3,
                   label=f"first action (warm-up, {np.nanmax(rtt[warm]):.0f} ms, not judged)")
    if held.any():
        ax.scatter(t[held], np.zeros(held.sum()), color="tab:orange", marker="|", s=40, zorder=3,
                   label=f"held previous action ({int(held.sum())})")
    ax.axhline(deadline_ms, color="k", ls="--", lw=0.8, label=f"deadline {deadline_ms:g} ms")
    if warmup_ms is not None:
        ax.plot([], [], " ", label=f"warm-up before tick 0: {warmup_ms:.0f} ms")
    finite = rtt[clock & np.isfinite(rtt)]
    top = max(deadline_ms, float(finite.max()) if finite.size else deadline_ms) * 1.15
    ax.set_ylim(0, top)
    ax.set_xlabel("control tick")
    ax.set_ylabel("round trip (ms)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return {"path": str(path), "points": int(len(t)), "held": int(held.sum())}


def plot_cdf(series: Sequence[tuple[str, Sequence[float]]], path: str | Path, *, deadlines_ms: Sequence[float],
             title: str) -> dict[str, Any]:
    """Empirical CDF of round trips, one curve per labelled series."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    counts = []
    for label, vals in series:
        v = np.sort(np.asarray([x for x in vals if x is not None], dtype=float))
        counts.append(int(v.size))
        if v.size:
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=f"{label} (n={v.size})")
    for d in sorted(set(deadlines_ms)):
        ax.axvline(d, color="k", ls="--", lw=0.8)
        ax.text(d, 0.02, f" {d:g} ms", fontsize=8)
    ax.set_xscale("log")
    from matplotlib.ticker import LogLocator, ScalarFormatter

    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    fmt = ScalarFormatter()
    fmt.set_scientific(False)
    ax.xaxis.set_major_formatter(fmt)
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax.set_xlabel("round trip (ms, log)")
    ax.set_ylabel("fraction of replies")
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if any(counts):
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return {"path": str(path), "points": int(sum(counts))}


def plot_success_vs_rate(rows: Sequence[dict[str, Any]], path: str | Path, *, title: str) -> dict[str, Any]:
    """Success rate (Wilson 95% CI) and deadline-miss rate against the control rate."""
    plt = _plt()
    rows = sorted(rows, key=lambda r: r["rate_hz"])
    hz = np.asarray([r["rate_hz"] for r in rows], dtype=float)
    sr = np.asarray([r["success_rate"] for r in rows], dtype=float)
    lo = np.asarray([r["success_ci95"][0] for r in rows], dtype=float)
    hi = np.asarray([r["success_ci95"][1] for r in rows], dtype=float)
    miss = np.asarray([r["deadline_miss_rate"] for r in rows], dtype=float)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    ax.errorbar(hz, sr, yerr=[sr - lo, hi - sr], marker="o", capsize=4, color="tab:green", label="success rate")
    ax.plot(hz, miss, marker="s", ls=":", color="tab:orange", label="deadline-miss rate")
    ax.set_xscale("log")
    ax.set_xticks(hz)
    ax.set_xticklabels([f"{h:g}" for h in hz])
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax.set_xlabel("control rate (Hz)")
    ax.set_ylabel("rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return {"path": str(path), "points": int(len(rows))}


def plot_success_bars(entries: Sequence[dict[str, Any]], path: str | Path, *, title: str) -> dict[str, Any]:
    """Several runs side by side: success rate (Wilson 95% CI) and deadline-miss rate, one
    row of panels per task.  ``entries``: dicts with ``task``, ``label``, ``success_rate``,
    ``success_ci95`` (lo, hi) and ``deadline_miss_rate``."""
    plt = _plt()
    tasks = list(dict.fromkeys(e["task"] for e in entries))
    per = [[e for e in entries if e["task"] == t] for t in tasks]
    height = sum(0.32 * len(rows) + 0.9 for rows in per)
    fig, axes = plt.subplots(len(tasks), 2, figsize=(10, max(2.4, height)), dpi=110, squeeze=False,
                             gridspec_kw={"height_ratios": [len(rows) for rows in per]})
    for (ax_s, ax_m), task, rows in zip(axes, tasks, per):
        y = np.arange(len(rows))[::-1]
        sr = np.asarray([e["success_rate"] for e in rows], dtype=float)
        lo = np.asarray([e["success_ci95"][0] for e in rows], dtype=float)
        hi = np.asarray([e["success_ci95"][1] for e in rows], dtype=float)
        miss = np.asarray([e["deadline_miss_rate"] for e in rows], dtype=float)
        err = np.clip([(sr - lo) * 100, (hi - sr) * 100], 0, None)  # a Wilson bound can sit a rounding error past the rate
        ax_s.barh(y, sr * 100, xerr=err, color="tab:green", alpha=0.8, capsize=3)
        ax_m.barh(y, miss * 100, color="tab:orange", alpha=0.8)
        for ax, vals, ends in ((ax_s, sr, hi), (ax_m, miss, miss)):
            ax.set_xlim(0, 100)
            ax.grid(axis="x", alpha=0.3)
            for yy, v, end in zip(y, vals, ends):  # the label right of the bar and its interval
                ax.text(min(end * 100 + 1.5, 90), yy, f"{v * 100:.0f}%", va="center", fontsize=7)
        ax_s.set_yticks(y)
        ax_s.set_yticklabels([e["label"] for e in rows], fontsize=8)
        ax_m.set_yticks([])
        ax_s.set_ylabel(task, fontsize=9)
    axes[-1][0].set_xlabel("success rate (%), 95% CI")
    axes[-1][1].set_xlabel("deadline-miss rate (%)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return {"path": str(path), "bars": len(entries), "tasks": tasks}
