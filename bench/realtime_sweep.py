"""Success and latency against the control period: shipped checkpoints served by a real
``rnrdp-serve``, driven by ``rnrdp-client --realtime`` at several control rates (a late
action means the previous one is held, so a faster rate is a tighter delay budget)::

    .venv/bin/python bench/realtime_sweep.py                      # Relocate RNR-DP and DP-DDIM-8
    .venv/bin/python bench/realtime_sweep.py --rates 50,100,200 --episodes 40 --json out.json

Every model is served by one server; each (model, rate) runs the same seeds with
``--sessions`` concurrent episodes.  Printed per model and rate: success rate, act latency
p50 / p99 and the share of missed deadlines.  ``--json`` writes the same figures (flat keys
``<model>.<rate>hz.<figure>``), so ``bench/compare_revisions.py`` can run it against two
revisions side by side.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from rnrdp_server.testing import ServerProcess

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = f"rnrdp={ROOT}/checkpoints/relocate-rnrdp,ddim8={ROOT}/checkpoints/relocate-dp:ddim8"


def run_rates(server: str, model: str, env: str, rates: list[float], episodes: int, sessions: int, seed: int,
              out: Path) -> dict:
    """One ``rnrdp-client --realtime`` run over every rate (the flat command line, which
    every revision of the client takes); the report it writes."""
    cmd = [sys.executable, "-m", "rnrdp_sim.cli", "--env", env, "--server", server, "--model", model, "--realtime",
           "--rate", *[f"{r:g}" for r in rates], "--episodes", str(episodes), "--sessions", str(sessions),
           "--seed", str(seed), "--out", str(out), "--no-plots", "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=out.parent)
    if r.returncode != 0:
        raise SystemExit(f"realtime_sweep: rnrdp-client exited {r.returncode}: {(r.stderr or r.stdout).strip()[-400:]}")
    return json.loads((out / "report.json").read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=DEFAULT_MODELS, help="NAME=CKPT[:SAMPLER],... served side by side")
    ap.add_argument("--env", default="Relocate")
    ap.add_argument("--rates", default="50,100,200", help="control rates in Hz (default 50,100,200)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per model and rate")
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        rates = [float(x) for x in args.rates.split(",")]
        models = dict(m.split("=", 1) for m in args.models.split(","))
    except ValueError:
        ap.error(f"--rates takes numbers and --models NAME=CKPT pairs (got {args.rates!r}, {args.models!r})")
    if args.episodes < 1 or args.sessions < 1 or any(r <= 0 for r in rates):
        ap.error("--episodes, --sessions and every rate must be positive")
    tmp = Path(tempfile.mkdtemp(prefix="rnrdp-rt-"))
    srv = ServerProcess([a for n, c in models.items() for a in ("--ckpt", f"{n}={c}")]
                        + ["--http", "127.0.0.1:0", "--log-level", "warning"]).start()
    flat: dict[str, float] = {}
    try:
        print(f"# {args.env}, {args.episodes} episodes per rate, {args.sessions} sessions, seeds {args.seed}+; "
              f"server {srv.ready_line}", flush=True)
        print(f"{'model':<8} {'rate Hz':>7} {'success':>8} {'p50 ms':>7} {'p99 ms':>7} {'missed':>7}")
        for name in models:
            rep = run_rates(srv.http, name, args.env, rates, args.episodes, args.sessions, args.seed, tmp / name)
            for run in rep["runs"]:
                s, key = run["summary"], f"{name}.{run['rate_hz']:g}hz"
                lat = s.get("latency_ms") or {}
                fig = {"success_rate": s.get("success_rate"), "latency_p50_ms": lat.get("p50"),
                       "latency_p99_ms": lat.get("p99"), "deadline_miss_rate": s.get("deadline_miss_rate")}
                flat.update({f"{key}.{k}": v for k, v in fig.items() if v is not None})
                print(f"{name:<8} {run['rate_hz']:>7g} {fig['success_rate']:>8.0%} {fig['latency_p50_ms']:>7.2f} "
                      f"{fig['latency_p99_ms']:>7.2f} {fig['deadline_miss_rate']:>7.1%}", flush=True)
    finally:
        srv.stop()
    if args.json:
        Path(args.json).write_text(json.dumps(flat, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
