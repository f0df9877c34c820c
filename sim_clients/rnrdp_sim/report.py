"""The JSON report, the per-step CSV, the plots, and ``--compare``'s side-by-side table."""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from rnrdp_sim.metrics import EpisodeResult, summarize

FORMAT = "rnrdp-client-report"
VERSION = 1


@dataclass
class RateRun:
    """The episodes of one control rate (lock-step runs have exactly one)."""

    rate_hz: float
    deadline_ms: float
    episodes: list[EpisodeResult]
    wall_s: float


def transport_of(server: str) -> str:
    return "zenoh" if server.strip().lower().startswith("zenoh") else "http"


def outage_report(clients: Sequence[Any]) -> dict[str, Any]:
    """The server outages a run's sessions rode out (``PolicyClient.outages``) and the
    sessions re-created without one (``recoveries``, e.g. evicted): count, seconds lost,
    and every event."""
    from rnrdp_client.resilience import summarize_outages

    events = []
    for i, c in enumerate(clients):
        for o in getattr(c, "outages", None) or []:
            events.append({"client": i, **o})
    events.sort(key=lambda o: o.get("started_at") or 0.0)
    return {**summarize_outages(events), "recoveries": sum(int(getattr(c, "recoveries", 0) or 0) for c in clients),
            "events": events}


def outage_line(o: dict[str, Any]) -> str:
    return (f"server outages ridden out: {o.get('count', 0)} ({o.get('seconds_lost', 0.0):.1f} s lost, "
            f"{o.get('sessions_recreated', 0)} session(s) re-created and re-laddered; {o.get('recoveries', 0)} recoveries in all)")


def build_report(
    *,
    env: dict[str, Any],
    model: dict[str, Any],
    server: str,
    mode: str,
    runs: Sequence[RateRun],
    settings: dict[str, Any],
    argv: Sequence[str] | None = None,
) -> dict[str, Any]:
    out_runs = []
    for r in runs:
        s = summarize(r.episodes, r.deadline_ms)
        s["wall_s"] = r.wall_s
        out_runs.append(
            {
                "rate_hz": r.rate_hz,
                "deadline_ms": r.deadline_ms,
                "summary": s,
                "episodes": [e.summary() for e in r.episodes],
                "timeline_episode": r.episodes[0].index if r.episodes else None,
                "timeline": r.episodes[0].timeline() if r.episodes else None,
            }
        )
    head = out_runs[0]["summary"] if out_runs else {}
    return {
        "format": FORMAT,
        "version": VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "argv": list(argv) if argv is not None else None,
        "env": env,
        "model": model,
        "policy_kind": model.get("kind"),
        "server": server,
        "transport": transport_of(server),
        "mode": mode,
        "settings": settings,
        # The first (or only) rate's headline numbers, for a quick look.
        "success_rate": head.get("success_rate"),
        "success_ci95": head.get("success_ci95"),
        "return_mean": head.get("return_mean"),
        "latency_ms": head.get("latency_ms"),
        "deadline_miss_rate": head.get("deadline_miss_rate"),
        "nfe_per_action": head.get("nfe_per_action"),
        "runs": out_runs,
        "plots": {},
    }


def write_steps_csv(runs: Sequence[RateRun], path: Path) -> int:
    cols = ["rate_hz", "episode", "seed", "session", "t", "rtt_ms", "queue_ms", "compute_ms", "nfe", "batch",
            "deadline_met", "held", "warmup", "stale_ticks", "reward", "success"]
    n = 0
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in runs:
            for e in r.episodes:
                for s in e.steps:
                    w.writerow([r.rate_hz, e.index, e.seed, e.session, s.t,
                                "" if s.rtt_ms is None else f"{s.rtt_ms:.4f}",
                                "" if s.queue_ms is None else f"{s.queue_ms:.4f}",
                                "" if s.compute_ms is None else f"{s.compute_ms:.4f}",
                                "" if s.nfe is None else f"{s.nfe:g}",
                                "" if s.batch is None else f"{s.batch:g}",
                                int(s.deadline_met), int(s.held), int(s.warmup), s.stale_ticks,
                                f"{s.reward:.6g}", int(s.success)])
                    n += 1
    return n


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


def _clean(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def write_outputs(report: dict[str, Any], runs: Sequence[RateRun], out_dir: Path, *, plots: bool = True) -> dict[str, Any]:
    """Write report.json, steps.csv and the PNGs into ``out_dir``; returns the report."""
    from rnrdp_sim import plots as P

    out_dir.mkdir(parents=True, exist_ok=True)
    report["steps_csv"] = {"path": str(out_dir / "steps.csv"), "rows": write_steps_csv(runs, out_dir / "steps.csv")}
    if plots and runs:
        kind = report["model"].get("kind", "?")
        name = report["model"].get("name", "?")
        env = report["env"].get("name", report["env"].get("env_id"))
        tr = report["transport"]
        r0 = report["runs"][0]
        if r0["timeline"] is not None:
            mode = f"real-time {r0['rate_hz']:g} Hz" if report["mode"] == "realtime" else "lock-step"
            report["plots"]["timeline"] = P.plot_timeline(
                r0["timeline"], out_dir / "latency_timeline.png", deadline_ms=r0["deadline_ms"],
                title=f"{env} / {name} ({kind}) over {tr}, {mode}: episode {r0['timeline_episode']} per-tick latency",
                warmup_ms=r0["episodes"][0].get("warmup_ms"),
            )
            report["plots"]["timeline"]["episode"] = r0["timeline_episode"]
        series = [(f"{r.rate_hz:g} Hz" if report["mode"] == "realtime" else f"{kind} / {tr}", [x for e in r.episodes for x in e.rtts])
                  for r in runs]
        report["plots"]["cdf"] = P.plot_cdf(
            series, out_dir / "latency_cdf.png", deadlines_ms=[r.deadline_ms for r in runs],
            title=f"{env} / {name} ({kind}) over {tr}: round-trip CDF",
        )
        if report["mode"] == "realtime" and len(runs) > 1:
            rows = [{"rate_hz": r["rate_hz"], **r["summary"]} for r in report["runs"]]
            report["plots"]["success_vs_rate"] = P.plot_success_vs_rate(
                rows, out_dir / "success_vs_rate.png", title=f"{env} / {name} ({kind}) over {tr}: success vs control rate",
            )
    with open(out_dir / "report.json", "w") as fh:
        json.dump(_clean(report), fh, indent=1, default=_json_default)
        fh.write("\n")
    return report


# ---------------------------------------------------------------------------- compare


def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def _pct(v: Any, spec: str = ".0f") -> str:
    return "-" if v is None else f"{100 * v:{spec}}%"


def column_names(reports: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    """Each report's column head: its model's name, with the report's label (its folder)
    added where two reports share a model name."""
    names = [str(rep.get("model", {}).get("name")) for _, rep in reports]
    return [f"{n} ({label})" if names.count(n) > 1 else n for n, (label, _) in zip(names, reports)]


def _outages_cell(o: dict[str, Any] | None) -> str:
    if not o:
        return "-"  # a report from before outages were counted
    return f"{o.get('count', 0)} ({o.get('seconds_lost', 0.0):.1f} s lost)"


def compare_rows(reports: Sequence[tuple[str, dict[str, Any]]]) -> tuple[list[str], list[list[str]]]:
    """One column per (report, rate), headed by the model's name; one row per quantity.
    Success and deadline misses are percentages; the success interval is Wilson's 95%."""
    cols: list[str] = []
    data: list[dict[str, str]] = []
    for name, (label, rep) in zip(column_names(reports), reports):
        for run in rep.get("runs", []):
            s = run["summary"]
            lat = s.get("latency_ms") or {}
            lo, hi = s.get("success_ci95") or (None, None)
            realtime = rep.get("mode") == "realtime"
            cols.append(name + (f" @ {run['rate_hz']:g} Hz" if realtime else ""))
            data.append(
                {
                    "env": str(rep.get("env", {}).get("name")),
                    "policy kind": str(rep.get("policy_kind")),
                    "report": label,
                    "transport": str(rep.get("transport")),
                    "mode": mode_label(rep) + (f" {run['rate_hz']:g} Hz" if realtime else ""),
                    "episodes": _fmt(s.get("episodes")),
                    "success (95% CI)": f"{_pct(s.get('success_rate'))} "
                    f"[{_fmt(None if lo is None else 100 * lo, '.0f')}, {_fmt(None if hi is None else 100 * hi, '.0f')}]",
                    "return (mean ± std)": f"{_fmt(s.get('return_mean'))} ± {_fmt(s.get('return_std'))}",
                    "latency p50 ms": _fmt(lat.get("p50")),
                    "latency p95 ms": _fmt(lat.get("p95")),
                    "latency p99 ms": _fmt(lat.get("p99")),
                    "latency max ms": _fmt(lat.get("max")),
                    "transport ms p50/p99": f"{_fmt((s.get('transport_ms') or {}).get('p50'))} / "
                    f"{_fmt((s.get('transport_ms') or {}).get('p99'))}",
                    "server compute ms p50": _fmt((s.get("compute_ms") or {}).get("p50")),
                    "deadline ms": _fmt(s.get("deadline_ms"), "g"),
                    "deadline-miss rate": _pct(s.get("deadline_miss_rate"), ".2f"),
                    "NFEs / action": _fmt(s.get("nfe_per_action"), ".3g"),
                    "server batch mean/max": f"{_fmt(s.get('batch_mean'), '.2f')} / {_fmt(s.get('batch_max'), 'g')}",
                    "warm-up ms (p50)": _fmt((s.get("warmup_ms") or {}).get("p50")),
                    "first action ms": _fmt((s.get("first_action_ms") or {}).get("p50")),
                    "server outages": _outages_cell(rep.get("outages")),
                }
            )
    rows = list(data[0].keys()) if data else []
    table = [[r] + [d[r] for d in data] for r in rows]
    return ["", *cols], table


def format_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    out = [line(header), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    return "\n".join(out)


def load_report(path: str | Path) -> dict[str, Any]:
    with open(path) as fh:
        rep = json.load(fh)
    if rep.get("format") != FORMAT:
        raise ValueError(f"{path}: not an rnrdp-client report (no format={FORMAT!r})")
    return rep


def load_reports(paths: Sequence[str | Path]) -> list[tuple[str, dict[str, Any]]]:
    """``(label, report)`` for each report file or run folder; the label is the folder's name."""
    reps = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            p = p / "report.json"
        label = p.parent.name if p.name == "report.json" else p.stem
        reps.append((label, load_report(p)))
    return reps


def mode_label(rep: dict[str, Any]) -> str:
    """"lock-step" or "real-time", as the tables and plots name a report's mode."""
    return "real-time" if rep.get("mode") == "realtime" else "lock-step"


def summary_entries(reports: Sequence[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """One entry per report for :func:`rnrdp_sim.plots.plot_success_bars`: its task, a
    "model, mode" label, its headline success and deadline-miss rates, its episode count,
    and its round-trip p50 / p99 with the deadline they are judged against."""
    out = []
    for _, rep in reports:
        runs = rep.get("runs") or [{}]
        s = runs[0].get("summary") or {}
        lat = rep.get("latency_ms") or {}
        out.append({
            "task": str(rep.get("env", {}).get("name")),
            "label": f"{rep.get('model', {}).get('name')}, {mode_label(rep)}",
            "success_rate": rep["success_rate"],
            "success_ci95": rep["success_ci95"],
            "deadline_miss_rate": rep.get("deadline_miss_rate") or 0.0,
            "episodes": s.get("episodes", (rep.get("settings") or {}).get("episodes")),
            "latency_p50": lat.get("p50"),
            "latency_p99": lat.get("p99"),
            "deadline_ms": runs[0].get("deadline_ms", s.get("deadline_ms")),
        })
    return out


def compare(paths: Sequence[str | Path], png: str | Path | None = None) -> str:
    """The side-by-side table; with ``png`` also a chart of success, deadline misses and
    latency against the deadline (:func:`rnrdp_sim.plots.plot_success_bars`)."""
    reps = load_reports(paths)
    if png is not None:
        from rnrdp_sim import plots as P

        P.plot_success_bars(summary_entries(reps), png, title="success, deadline misses and latency, side by side")
    header, rows = compare_rows(reps)
    return format_table(header, rows)
