"""Success and deadline misses against delay: shipped checkpoints served by a real
``rnrdp-serve``, driven by ``rnrdp-client --realtime``, with a delay added to every act::

    .venv/bin/python bench/delay_sweep.py                              # Relocate RNR-DP and DP-DDIM-8
    .venv/bin/python bench/delay_sweep.py --delays 0,10,20,40,80 --episodes 100 --png delay.png --json delay.json
    .venv/bin/python bench/delay_sweep.py --axis forward --delays 0,5,10,20    # slower hardware

Two axes: ``--axis latency`` (default) delays every reply on its way back to the robot
(``rnrdp-client --added-latency-ms D``, a network hop; one server for every delay);
``--axis forward`` makes every forward on the server D ms longer (``rnrdp-serve
--forward-delay-ms D``, slower hardware; one server per delay).  Each delay is also counted
in control steps, ``d = ceil(D / period)`` with period = 1 / the control rate, as the RTC
paper counts inference delay.

Every (delay, model) runs the same seeds with ``--sessions`` concurrent episodes.  Printed
per model and delay: success rate with its 95% Wilson interval, the share of missed
deadlines and the act latency p50 / p99 (also in control steps).  ``--json`` writes the
same figures as flat keys ``<model>.<delay>ms.<figure>``, so ``bench/compare_revisions.py``
can run it; ``--png`` plots success and deadline misses against the delay, one curve per
model.  ``--serve-arg=--flag=value`` (repeatable) or ``--serve-args "..."`` go to every
server; ``--tell-server`` also gives each delay's server ``--expected-latency-ms D``.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from rnrdp_server.testing import ServerProcess

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = f"rnrdp={ROOT}/checkpoints/relocate-rnrdp,ddim8={ROOT}/checkpoints/relocate-dp:ddim8"
FIGURES = ("success_rate", "success_ci95_lo", "success_ci95_hi", "deadline_miss_rate", "latency_p50_ms",
           "latency_p99_ms", "delay_steps", "latency_p50_steps", "episodes")


def steps_of(ms: float, period_ms: float) -> int:
    """``ceil(ms / period)``: control steps that pass within ``ms`` (a hair of float error
    forgiven, so 20 ms at 100 Hz is 2 steps, not 3)."""
    return max(0, math.ceil(ms / period_ms - 1e-9))


def parse_models(text: str) -> dict[str, str]:
    """``NAME=CKPT[:MODE],...`` as ``{name: spec}``; a ValueError naming the bad entry."""
    out: dict[str, str] = {}
    for part in text.split(","):
        name, sep, ckpt = part.strip().partition("=")
        if not sep or not name or not ckpt:
            raise ValueError(f"--models takes NAME=CKPT[:MODE] entries, got {part!r}")
        if name in out:
            raise ValueError(f"--models names {name!r} twice")
        out[name] = ckpt
    return out


def parse_delays(text: str) -> list[float]:
    out = []
    for part in text.split(","):
        try:
            d = float(part)
        except ValueError:
            raise ValueError(f"--delays takes numbers of ms, got {part!r}") from None
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"--delays must be finite and >= 0, got {part!r}")
        out.append(d)
    if len(set(out)) != len(out):
        raise ValueError(f"--delays repeats a delay: {text!r}")
    return out


def serve(models: dict[str, str], extra: list[str]) -> ServerProcess:
    args = [a for n, c in models.items() for a in ("--ckpt", f"{n}={c}")]
    try:
        return ServerProcess(args + ["--http", "127.0.0.1:0", "--log-level", "warning", *extra]).start()
    except RuntimeError as e:  # its log's last line says why (a bad --serve-arg, a missing checkpoint)
        last = [ln for ln in str(e).splitlines() if ln.strip()][-1:] or ["?"]
        raise SystemExit(f"delay_sweep: rnrdp-serve {shlex.join(extra)} did not start: {last[0].strip()}") from None


def server_args(axis: str, delay: float, tell: bool, extra: list[str]) -> list[str]:
    """The flags of the server that runs delay point ``delay`` (``extra`` last: the caller's word wins)."""
    own = ["--forward-delay-ms", f"{delay:g}"] if axis == "forward" else []
    if tell:
        own += ["--expected-latency-ms", f"{delay:g}"]
    return own + list(extra)


def run_point(server: str, model: str, args, delay: float, out: Path) -> dict:
    """One ``rnrdp-client --realtime`` run (the flat command line, which every revision of
    the client takes; ``--added-latency-ms`` only where there is latency to add); its report."""
    cmd = [sys.executable, "-m", "rnrdp_sim.cli", "--env", args.env, "--server", server, "--model", model,
           "--realtime", "--episodes", str(args.episodes), "--sessions", str(args.sessions), "--seed", str(args.seed),
           "--out", str(out), "--no-plots", "--no-progress"]
    if args.rate:
        cmd += ["--rate", f"{args.rate:g}"]
    if args.max_steps:
        cmd += ["--max-steps", str(args.max_steps)]
    if args.axis == "latency" and delay > 0:
        cmd += ["--added-latency-ms", f"{delay:g}"]
    if args.acts_in_flight > 1:
        cmd += ["--acts-in-flight", str(args.acts_in_flight)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=out.parent)
    if r.returncode != 0:
        raise SystemExit(f"delay_sweep: rnrdp-client ({model}, {delay:g} ms) exited {r.returncode}: "
                         f"{(r.stderr or r.stdout).strip()[-400:]}")
    return json.loads((out / "report.json").read_text())


def figures(rep: dict, delay: float) -> dict[str, Any]:
    """The sweep's numbers of one run's report (its one rate)."""
    run = rep["runs"][0]
    s, period_ms = run["summary"], 1000.0 / run["rate_hz"]
    lat = s.get("latency_ms") or {}
    lo, hi = s.get("success_ci95") or (None, None)
    p50 = lat.get("p50")
    return {"success_rate": s.get("success_rate"), "success_ci95_lo": lo, "success_ci95_hi": hi,
            "deadline_miss_rate": s.get("deadline_miss_rate"), "latency_p50_ms": p50,
            "latency_p99_ms": lat.get("p99"), "delay_steps": steps_of(delay, period_ms),
            "latency_p50_steps": None if p50 is None else steps_of(p50, period_ms), "episodes": s.get("episodes"),
            "rate_hz": run["rate_hz"]}


def _cell(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(rows: dict[tuple[str, float], dict[str, Any]]) -> str:
    head = (f"{'model':<10} {'delay ms':>8} {'d':>3} {'success':>8} {'95% CI':>13} {'missed':>7} "
            f"{'p50 ms':>7} {'p99 ms':>7} {'p50 d':>5}")
    lines = [head]
    order = list(dict.fromkeys(n for n, _ in rows))  # models as given, each one's delays ascending
    for (name, delay), f in sorted(rows.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1])):
        ci = f"[{_cell(f['success_ci95_lo'], '.0%')}, {_cell(f['success_ci95_hi'], '.0%')}]"
        lines.append(f"{name:<10} {delay:>8g} {f['delay_steps']:>3} {_cell(f['success_rate'], '.0%'):>8} {ci:>13} "
                     f"{_cell(f['deadline_miss_rate'], '.1%'):>7} {_cell(f['latency_p50_ms'], '.2f'):>7} "
                     f"{_cell(f['latency_p99_ms'], '.2f'):>7} {_cell(f['latency_p50_steps'], 'd'):>5}")
    return "\n".join(lines)


def flat(rows: dict[tuple[str, float], dict[str, Any]]) -> dict[str, float]:
    return {f"{name}.{delay:g}ms.{k}": f[k] for (name, delay), f in rows.items() for k in FIGURES
            if f.get(k) is not None}


def plot(rows: dict[tuple[str, float], dict[str, Any]], path: Path, *, title: str, axis: str, rate_hz: float) -> None:
    """Two panels against the delay (ms below, control steps above): success with its
    Wilson 95% CI as error bars, and the deadline-miss share; one curve per model."""
    what = "added reply latency" if axis == "latency" else "added forward time"
    plot_curves(rows, path, title=title, xlabel=f"{what} (ms)", rate_hz=rate_hz)


def plot_curves(rows: dict[tuple[str, float], dict[str, Any]], path: Path, *, title: str, xlabel: str,
                rate_hz: float | None = None) -> None:
    """Success (Wilson 95% CI error bars) and the deadline-miss share against the x of each
    ``(model, x)`` row, one curve per model; with ``rate_hz``, x is in ms and a top axis
    counts it in control periods (``bench/switch_sweep.py`` plots against ``d`` itself)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, (ax_s, ax_m) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    names = list(dict.fromkeys(n for n, _ in rows))
    xs = sorted({d for _, d in rows})
    nudge = 0.012 * ((xs[-1] - xs[0]) or 1.0)  # side by side, so equal points' error bars both show
    for i, name in enumerate(names):
        pts = sorted((d, f) for (n, d), f in rows.items() if n == name)
        x = [d + (i - (len(names) - 1) / 2) * nudge for d, _ in pts]
        sr = [100 * f["success_rate"] for _, f in pts]
        err = [[max(0.0, s - 100 * f["success_ci95_lo"]) for s, (_, f) in zip(sr, pts)],
               [max(0.0, 100 * f["success_ci95_hi"] - s) for s, (_, f) in zip(sr, pts)]]
        ax_s.errorbar(x, sr, yerr=err, marker="o", capsize=4, label=name)
        ax_m.plot(x, [100 * f["deadline_miss_rate"] for _, f in pts], marker="s", label=name)
    for ax, ylabel in ((ax_s, "success (%), 95% Wilson CI"), (ax_m, "deadline misses (% of ticks)")):
        ax.set_xticks(xs)
        ax.set_xticklabels([f"{d:g}" for d in xs])
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        if rate_hz:
            period_ms = 1000.0 / rate_hz
            top = ax.secondary_xaxis("top", functions=(lambda ms: ms / period_ms, lambda d: d * period_ms))
            top.set_xlabel(f"control steps at {rate_hz:g} Hz ({period_ms:g} ms each)", fontsize=8)
            top.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def control_hz(server: str, models: dict[str, str], rate: float | None) -> float | None:
    """``--rate``, else the control rate ``/models`` gives the first model (every model
    runs on the one env, so at its one rate); ``None`` where it gives none (the client
    then runs at the env's own rate, which each report names)."""
    if rate:
        return rate
    from rnrdp_client import list_models

    entries = {m["name"]: m for m in list_models(server)}
    hz = (entries.get(next(iter(models))) or {}).get("control_hz")
    return float(hz) if hz else None


def execution_lines(server: str, models: dict[str, str]) -> list[str]:
    """One ``# NAME: ...`` line per served model: its execution and, where it has them, the
    switch step ``d`` and DP's plan shift ``L`` with ``/models``' own words on how each was
    chosen, so a sweep's table keeps the settings that its automatic values took."""
    from rnrdp_client import list_models

    out = []
    for m in list_models(server):
        if m.get("name") not in models:
            continue
        parts = [f"execution {m.get('execution') or '-'}"]
        if m.get("delay_steps") is not None:
            parts.append(f"d = {m['delay_steps']} ({m.get('delay_source') or 'given'})")
        if m.get("latency_steps") is not None:
            parts.append(f"L = {m['latency_steps']} ({m.get('latency_source') or 'given'})")
        out.append(f"# {m['name']}: " + "; ".join(parts))
    return out


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        print(f"delay_sweep: {message}", file=sys.stderr, flush=True)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="Relocate")
    ap.add_argument("--models", default=DEFAULT_MODELS, help="NAME=CKPT[:MODE],... served side by side")
    ap.add_argument("--delays", default="0,10,20,40,80", help="delays in ms (default 0,10,20,40,80)")
    ap.add_argument("--axis", choices=("latency", "forward"), default="latency",
                    help="latency: every reply D ms late at the client (default); forward: every server forward "
                         "D ms longer")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per model and delay")
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=None, metavar="HZ", help="control rate (default: the task's)")
    ap.add_argument("--max-steps", type=int, default=None, help="cut episodes short (quick runs)")
    ap.add_argument("--serve-arg", action="append", default=[], metavar="=FLAG[=VALUE]",
                    help="one more rnrdp-serve argument, e.g. --serve-arg=--delay-steps=3 (repeatable)")
    ap.add_argument("--serve-args", default="", metavar='"FLAGS"', help="more rnrdp-serve arguments, shell-quoted")
    ap.add_argument("--tell-server", "--expected-latency", dest="tell_server", action="store_true",
                    help="give each delay's server --expected-latency-ms D (the async DP modes' and lookahead's delay budget)")
    ap.add_argument("--acts-in-flight", type=int, default=1, metavar="K",
                    help="each session sends every tick's observation while fewer than K of its requests are in "
                         "flight, without waiting for the replies before it (client and server --acts-in-flight K; "
                         "default 1: one request at a time)")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="keep every run's report.json under DIR/<model>-<delay>ms (default: a temporary folder, removed)")
    ap.add_argument("--png", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-progress", action="store_true")
    return ap


def check(ap: argparse.ArgumentParser, args) -> tuple[dict[str, str], list[float], list[str]]:
    try:
        models, delays = parse_models(args.models), parse_delays(args.delays)
        extra = list(args.serve_arg) + shlex.split(args.serve_args)
    except ValueError as e:
        ap.error(str(e))
    if not 1 <= args.acts_in_flight <= 64:
        ap.error(f"--acts-in-flight must be in [1, 64], got {args.acts_in_flight}")
    if args.acts_in_flight > 1:
        extra = ["--acts-in-flight", str(args.acts_in_flight), *extra]
    for opt, v in (("--episodes", args.episodes), ("--sessions", args.sessions), ("--max-steps", args.max_steps or 1)):
        if v < 1:
            ap.error(f"{opt} must be >= 1, got {v}")
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        ap.error(f"--rate must be > 0, got {args.rate:g}")
    if args.tell_server and args.axis == "forward":
        ap.error("--tell-server goes with --axis latency (a slower forward the server measures itself)")
    return models, delays, extra


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    models, delays, extra = check(ap, args)
    from tqdm import tqdm

    tmp = Path(args.out).resolve() if args.out else Path(tempfile.mkdtemp(prefix="rnrdp-delay-"))
    tmp.mkdir(parents=True, exist_ok=True)
    # one server for the whole sweep unless each delay point needs its own flags
    per_delay = args.axis == "forward" or args.tell_server
    rows: dict[tuple[str, float], dict[str, Any]] = {}
    bar = tqdm(total=len(delays) * len(models), desc="delay sweep", unit="run", disable=args.no_progress,
               file=sys.stderr, dynamic_ncols=True)
    srv = None
    try:
        if not per_delay:
            srv = serve(models, extra)
        for delay in delays:
            if per_delay:
                srv = serve(models, server_args(args.axis, delay, args.tell_server, extra))
            try:
                if not rows:
                    hz = control_hz(srv.http, models, args.rate)
                    bar.write(f"# {args.env}, {args.axis} axis, {args.episodes} episodes per point, {args.sessions} "
                              f"sessions, seeds {args.seed}+, {'the env' if hz is None else f'{hz:g} Hz'}, "
                              f"{args.acts_in_flight} act(s) in flight per session; "
                              f"server {srv.ready_line}")
                if per_delay or not rows:
                    for line in execution_lines(srv.http, models):
                        bar.write(f"{line} (at {delay:g} ms)" if per_delay else line)
                for name in models:
                    bar.set_postfix(model=name, delay=f"{delay:g}ms", refresh=True)
                    rep = run_point(srv.http, name, args, delay, tmp / f"{name}-{delay:g}ms")
                    rows[(name, delay)] = figures(rep, delay)
                    bar.update(1)
            finally:
                if per_delay:
                    srv.stop()
    finally:
        bar.close()
        if srv is not None and not per_delay:
            srv.stop()
        if not args.out:
            shutil.rmtree(tmp, ignore_errors=True)
    rate_hz = next(iter(rows.values()))["rate_hz"]  # the rate the client ran at
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(flat(rows), indent=2) + "\n")
    if args.png:
        plot(rows, Path(args.png), rate_hz=rate_hz, axis=args.axis,
             title=f"{args.env}: success and deadline misses against {args.axis} delay "
                   f"({args.episodes} episodes per point)")
        print(f"plot: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
