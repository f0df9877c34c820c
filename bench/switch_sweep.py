"""DP async / RTC against the switch step ``d``: success and deadline misses in real time,
one ``rnrdp-serve --delay-steps D`` per point, driven by ``rnrdp-client --realtime``::

    .venv/bin/python bench/switch_sweep.py --env RollBall --rate 20 --steps 1,2,3 --episodes 100 \\
        --models async=checkpoints/rollball-dp:ddim8-async,rtc=checkpoints/rollball-dp:ddim8-rtc --png d.png
    .venv/bin/python bench/switch_sweep.py ... --latency-ms 100 --acts-in-flight 4 --serve-arg=--dp-latency-steps=auto

``d`` is the control steps between the act that starts a chunk in the background and the
act that switches to it (:mod:`rnrdp_server.execution`).  The automatic ``d`` counts the
chunk's measured time; served beside other sessions' acts and simulators a chunk takes
longer, and a switch that comes too early waits.  This sweep shows what each ``d`` costs.
``--latency-ms D`` delays every reply by D ms at the client and tells each server
(``--expected-latency-ms D``).  Printed per model and ``d``: success with its 95% Wilson
interval, missed deadlines, act p50 / p99.  ``--json`` writes flat keys
``<model>.d<D>.<figure>``; ``--plot JSON`` redraws a PNG from such a file without running.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from delay_sweep import FIGURES, _Parser, figures, parse_models, plot_curves, run_point, serve  # noqa: E402


def parse_steps(text: str) -> list[int]:
    try:
        steps = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--steps expects ints >= 1 such as 1,2,3, got {text!r}") from None
    if not steps or min(steps) < 1 or len(set(steps)) != len(steps):
        raise ValueError(f"--steps expects distinct ints >= 1 such as 1,2,3, got {text!r}")
    return sorted(steps)


def table(rows: dict[tuple[str, int], dict[str, Any]]) -> str:
    out = [f"{'model':<12} {'d':>2}  {'success':>7}  {'95% CI':>12}  {'missed':>6}  {'p50 ms':>7}  {'p99 ms':>7}"]
    for (name, d), f in rows.items():
        ci = f"[{100 * f['success_ci95_lo']:.0f}%, {100 * f['success_ci95_hi']:.0f}%]"
        out.append(f"{name:<12} {d:>2}  {100 * f['success_rate']:>6.0f}%  {ci:>12}  {100 * f['deadline_miss_rate']:>5.1f}%"
                   f"  {f['latency_p50_ms']:>7.2f}  {f['latency_p99_ms']:>7.2f}")
    return "\n".join(out)


def flat(rows: dict[tuple[str, int], dict[str, Any]]) -> dict[str, float]:
    return {f"{n}.d{d}.{k}": f[k] for (n, d), f in rows.items() for k in FIGURES if f.get(k) is not None}


def unflat(data: dict[str, float]) -> dict[tuple[str, int], dict[str, Any]]:
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for key, v in data.items():
        name, d, fig = key.rsplit(".", 2)
        rows.setdefault((name, int(d[1:])), {})[fig] = v
    return dict(sorted(rows.items()))


def plot(rows: dict[tuple[str, int], dict[str, Any]], path: Path, *, title: str) -> None:
    """Success (95% CI error bars) and the deadline-miss share against ``d``, one curve per model."""
    plot_curves(rows, path, title=title, xlabel="switch step d (control periods from a chunk's start to its switch)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="RollBall")
    ap.add_argument("--models", default=None, help="NAME=CKPT:ddimN-async|ddimN-rtc,... served side by side")
    ap.add_argument("--steps", default="1,2,3", help="switch steps d (default 1,2,3)")
    ap.add_argument("--latency-ms", type=float, default=0.0, help="every reply this late at the client (default 0)")
    ap.add_argument("--acts-in-flight", type=int, default=1, metavar="K")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=None, metavar="HZ")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--serve-arg", action="append", default=[], metavar="=FLAG[=VALUE]")
    ap.add_argument("--out", default=None, metavar="DIR", help="keep every run's report.json under DIR/<model>-d<D>")
    ap.add_argument("--png", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", default=None, metavar="JSON", help="only redraw --png from this --json file")
    ap.add_argument("--title", default=None)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.plot:
        if not args.png:
            ap.error("--plot needs --png")
        try:
            rows = unflat(json.loads(Path(args.plot).read_text()))
        except (OSError, ValueError) as e:
            ap.error(f"--plot {args.plot}: {e}")
        plot(rows, Path(args.png), title=args.title or Path(args.plot).stem)
        print(table(rows))
        return 0
    if not args.models:
        ap.error("--models is required (DP -async / -rtc checkpoints)")
    try:
        models, steps = parse_models(args.models), parse_steps(args.steps)
    except ValueError as e:
        ap.error(str(e))
    if not (args.latency_ms >= 0) or not 1 <= args.acts_in_flight <= 64 or args.episodes < 1 or args.sessions < 1:
        ap.error("--latency-ms must be >= 0, --acts-in-flight in [1, 64], --episodes and --sessions >= 1")
    args.axis = "latency"  # run_point adds the reply latency the way delay_sweep's latency axis does
    extra = list(args.serve_arg)
    if args.acts_in_flight > 1:
        extra = ["--acts-in-flight", str(args.acts_in_flight), *extra]
    if args.latency_ms:
        extra = ["--expected-latency-ms", f"{args.latency_ms:g}", *extra]
    tmp = Path(args.out).resolve() if args.out else Path(tempfile.mkdtemp(prefix="rnrdp-switch-"))
    tmp.mkdir(parents=True, exist_ok=True)
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for d in steps:
        srv = serve(models, ["--delay-steps", str(d), *extra])
        try:
            for name in models:
                rep = run_point(srv.http, name, args, args.latency_ms, tmp / f"{name}-d{d}")
                rows[(name, d)] = figures(rep, args.latency_ms)
                print(f"# {name} d={d}: {100 * rows[(name, d)]['success_rate']:.0f}%", file=sys.stderr, flush=True)
        finally:
            srv.stop()
    print(f"# {args.env}, {args.episodes} episodes per point, {args.sessions} sessions, seeds {args.seed}+, "
          f"reply latency {args.latency_ms:g} ms, {args.acts_in_flight} act(s) in flight; serve args "
          f"{shlex.join(extra) or '(none)'}")
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(flat(rows), indent=1, sort_keys=True))
    if args.png:
        plot(rows, Path(args.png), title=args.title or f"{args.env}: DP async / RTC against the switch step d")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
