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
    """Success and deadline-miss rates (%, success with its Wilson 95% CI) against the control rate."""
    plt = _plt()
    rows = sorted(rows, key=lambda r: r["rate_hz"])
    hz = np.asarray([r["rate_hz"] for r in rows], dtype=float)
    sr = np.asarray([r["success_rate"] for r in rows], dtype=float)
    lo = np.asarray([r["success_ci95"][0] for r in rows], dtype=float)
    hi = np.asarray([r["success_ci95"][1] for r in rows], dtype=float)
    miss = np.asarray([r["deadline_miss_rate"] for r in rows], dtype=float)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    err = np.clip([(sr - lo) * 100, (hi - sr) * 100], 0, None)
    ax.errorbar(hz, sr * 100, yerr=err, marker="o", capsize=4, color="tab:green", label="success (%), 95% CI")
    ax.plot(hz, miss * 100, marker="s", ls=":", color="tab:orange", label="deadline-miss rate (%)")
    ax.set_xscale("log")
    ax.set_xticks(hz)
    ax.set_xticklabels([f"{h:g}" for h in hz])
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
    ax.set_xlabel("control rate (Hz)")
    ax.set_ylabel("%")
    ax.set_ylim(-2, 102)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return {"path": str(path), "points": int(len(rows))}


def plot_success_bars(entries: Sequence[dict[str, Any]], path: str | Path, *, title: str) -> dict[str, Any]:
    """Several runs side by side, one row of panels per task: success (%, Wilson 95% CI, the
    episode count beside each bar), deadline misses (%), and, where the entries carry it,
    latency (round-trip p50 and p99 per model against its deadline, log scale).

    ``entries``: dicts with ``task``, ``label``, ``success_rate``, ``success_ci95`` (lo, hi)
    and ``deadline_miss_rate``; optionally ``episodes``, ``latency_p50``, ``latency_p99`` and
    ``deadline_ms``.  A 0% success draws no bar: a red "0%" at the axis and its interval as a
    dotted line.  Returns ``{"path", "bars", "tasks", "panels", "axes"}``."""
    plt = _plt()
    tasks = list(dict.fromkeys(e["task"] for e in entries))
    per = [[e for e in entries if e["task"] == t] for t in tasks]
    latency = any(e.get("latency_p50") is not None or e.get("latency_p99") is not None for e in entries)
    panels = ["success", "deadline misses"] + (["latency"] if latency else [])
    height = sum(0.32 * len(rows) + 0.9 for rows in per)
    fig, axes = plt.subplots(len(tasks), len(panels), figsize=(5 * len(panels), max(2.4, height)), dpi=110,
                             squeeze=False, gridspec_kw={"height_ratios": [len(rows) for rows in per]})
    for row_axes, task, rows in zip(axes, tasks, per):
        ax_s, ax_m = row_axes[0], row_axes[1]
        y = np.arange(len(rows))[::-1]
        sr = np.asarray([e["success_rate"] for e in rows], dtype=float)
        lo = np.asarray([e["success_ci95"][0] for e in rows], dtype=float)
        hi = np.asarray([e["success_ci95"][1] for e in rows], dtype=float)
        miss = np.asarray([e["deadline_miss_rate"] for e in rows], dtype=float)
        n_eps = [e.get("episodes") for e in rows]
        some = sr > 0
        err = np.clip([(sr - lo) * 100, (hi - sr) * 100], 0, None)  # a Wilson bound can sit a rounding error past the rate
        if some.any():
            ax_s.barh(y[some], sr[some] * 100, color="tab:green", alpha=0.8)
            ax_s.errorbar(sr[some] * 100, y[some], xerr=err[:, some], fmt="none", ecolor="k", elinewidth=0.9, capsize=3)
        for yy, h in zip(y[~some], hi[~some]):  # 0%: no bar, its interval dotted
            ax_s.plot([0, h * 100], [yy, yy], ls=":", color="0.45", lw=1.0)
            ax_s.plot([0], [yy], marker="x", color="tab:red", ms=6, mew=1.5, clip_on=False, zorder=3)
        for yy, v, h, n in zip(y, sr, hi, n_eps):
            count = f" (n={n})" if n is not None else ""
            if v > 0:
                ax_s.text(h * 100 + 1.5, yy, f"{v * 100:.0f}%{count}", va="center", fontsize=7)
            else:
                ax_s.text(h * 100 + 1.5, yy, f"0%{count}, 95% CI to {h * 100:.0f}%", va="center", fontsize=7,
                          color="tab:red", fontweight="bold")
        ax_m.barh(y, miss * 100, color="tab:orange", alpha=0.8)
        for yy, v in zip(y, miss):
            ax_m.text(v * 100 + 1.5, yy, f"{v * 100:.0f}%", va="center", fontsize=7)
        for ax in (ax_s, ax_m):
            ax.set_xlim(0, 130)  # room for the labels right of a full bar
            ax.set_xticks(range(0, 101, 20))
            ax.grid(axis="x", alpha=0.3)
            ax.set_ylim(-0.6, len(rows) - 0.4)
        ax_s.set_yticks(y)
        ax_s.set_yticklabels([e["label"] for e in rows], fontsize=8)
        ax_m.set_yticks([])
        ax_s.set_ylabel(task, fontsize=9)
        if latency:
            ax_l = row_axes[2]
            for yy, e in zip(y, rows):
                p50, p99, d = e.get("latency_p50"), e.get("latency_p99"), e.get("deadline_ms")
                if p50 is not None and p99 is not None:
                    ax_l.plot([p50, p99], [yy, yy], color="tab:blue", lw=1.2, alpha=0.6)
                if p50 is not None:
                    ax_l.plot([p50], [yy], "o", color="tab:blue", ms=5)
                if p99 is not None:
                    ax_l.plot([p99], [yy], "D", color="tab:purple", ms=5)
                    over = d is not None and p99 > d
                    ax_l.annotate(f"{p50:.3g} / {p99:.3g} ms" if p50 is not None else f"{p99:.3g} ms", (p99, yy),
                                  xytext=(6, 0), textcoords="offset points", va="center", fontsize=7,
                                  color="tab:red" if over else "k")
                if d is not None:
                    ax_l.plot([d, d], [yy - 0.38, yy + 0.38], color="k", ls="--", lw=1.0)
            ax_l.set_xscale("log")
            ax_l.set_yticks([])
            ax_l.set_ylim(-0.6, len(rows) - 0.4)
            ax_l.grid(axis="x", alpha=0.3, which="both")
            vals = [v for e in rows for v in (e.get("latency_p50"), e.get("latency_p99"), e.get("deadline_ms"))
                    if v is not None and v > 0]
            if vals:
                ax_l.set_xlim(min(vals) / 2, max(vals) * 6)  # room for the value labels
    top = axes[0]
    top[0].set_title("success (%), 95% CI; n = episodes", fontsize=9)
    top[1].set_title("deadline misses (%)", fontsize=9)
    axes[-1][0].set_xlabel("success rate (%)")
    axes[-1][1].set_xlabel("deadline-miss rate (%)")
    if latency:
        from matplotlib.lines import Line2D

        top[2].set_title("round trip p50 / p99 vs deadline", fontsize=9)
        axes[-1][2].set_xlabel("round trip (ms, log)")
        top[2].legend(handles=[Line2D([], [], marker="o", ls="", color="tab:blue", label="p50"),
                               Line2D([], [], marker="D", ls="", color="tab:purple", label="p99"),
                               Line2D([], [], ls="--", color="k", label="deadline")],
                      fontsize=7, loc="upper right", framealpha=0.85)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, format="png")
    n_axes = len(fig.axes)
    plt.close(fig)
    return {"path": str(path), "bars": len(entries), "tasks": tasks, "panels": panels, "axes": n_axes}
