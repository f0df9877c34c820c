"""How many 20 Hz sessions one server holds with p99 act latency under 50 ms.

Starts ``rnrdp-serve`` (``--device`` as given, ``--max-batch`` the largest load,
``--init noise``, ``--precision`` as given) on the Relocate-sized model and runs paced
sessions (each sends one act every 1/``--hz`` s) at growing loads over HTTP and Zenoh,
driven by ``--procs`` load-generator processes (``bench/scale_load.py``), until a load's
p99 goes over ``--p99-ms`` or a load generator falls behind its pace.  Prints one line per
load and the largest load that held::

    python bench/gpu_capacity.py --device cuda --loads 64,256,512,1024,1536,2048 --procs 12
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from rnrdp_server.testing import RELOCATE_SIZED, ServerProcess, free_port, make_checkpoint
from scale_load import run_load


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--loads", default="64,256,512,1024,1536,2048")
    ap.add_argument("--hz", type=float, default=20.0)
    ap.add_argument("--p99-ms", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=2.0, help="measured seconds per load, about")
    ap.add_argument("--procs", type=int, default=8)
    ap.add_argument("--transports", default="zenoh,http")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    loads = [int(x) for x in args.loads.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="rnrdp-cap-"))
    ckpt = make_checkpoint(tmp / "relocate.pt", "rnrdp", **RELOCATE_SIZED)
    rng = np.random.default_rng(0)
    pool = [rng.uniform(-1, 1, 39).astype(np.float32) for _ in range(16)]
    zport = free_port()
    srv = ServerProcess(
        ["--ckpt", f"relocate={ckpt}", "--device", args.device, "--precision", args.precision, "--max-batch", str(max(loads)),
         "--init", "noise", "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         "--max-sessions", str(4 * max(loads) + 100), "--log-level", "warning"],
        ready_timeout=300,
    ).start()
    print(f"# server: {srv.ready_line}", flush=True)
    n = max(4, int(args.seconds * args.hz))
    out: dict = {"hz": args.hz, "p99_ms": args.p99_ms, "rows": []}
    try:
        for tr in args.transports.split(","):
            url = srv.http if tr == "http" else f"tcp/127.0.0.1:{zport}"
            held = 0
            for S in loads:
                t = time.perf_counter()
                r = run_load(tr, url, "relocate", S, n, pool, f"cap{tr}{S}", procs=args.procs, rate_hz=args.hz)
                paced = r["actions_per_s"] >= 0.9 * S * args.hz  # the generators kept their pace
                ok = r["p99_ms"] <= args.p99_ms and paced
                out["rows"].append(r)
                print(f"  {tr:5s} {S:5d} sessions at {args.hz:g} Hz: {r['actions_per_s']:8.0f} act/s (paced {S * args.hz:.0f})  "
                      f"p50 {r['p50_ms']:6.1f} ms  p99 {r['p99_ms']:6.1f} ms  {'held' if ok else 'NOT held'}  "
                      f"({time.perf_counter() - t:.0f} s)", flush=True)
                if not ok:
                    break
                held = S
            out[f"{tr}_held"] = held
            print(f"  {tr}: {held} sessions at {args.hz:g} Hz held with p99 <= {args.p99_ms:g} ms (target >= 1000)", flush=True)
    finally:
        srv.stop()
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
