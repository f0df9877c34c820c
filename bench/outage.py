"""What a server restart costs a control loop: kill -9 mid-episode, start it again, and
measure what ``PolicyClient(retry_s=...)`` lost.

::

    .venv/bin/python bench/outage.py                  # HTTP and Zenoh, 3 trials each, ~2 minutes
    .venv/bin/python bench/outage.py --trials 5 --down-s 2

Per trial: a server with the shipped ``relocate-rnrdp`` (f = 32), one session acting
in lock-step; at act ``--kill-at`` the server gets SIGKILL, stays down ``--down-s``
seconds and is started again (its own start: load, compile, warm-up).  Printed per
transport, medians over the trials: the seconds the client lost (first failed attempt to
the next action in hand, ``PolicyClient.outages``), of which the server was not ready
(kill to its ready line), the rest the client's own (its backoff, reconnect, and the
re-created session's laddering); the failed attempts; and the act latency before and
after.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient
from rnrdp_server.testing import ServerProcess, free_port

ROOT = Path(__file__).resolve().parents[1]


def trial(transport: str, ckpt: str, steps: int, kill_at: int, down_s: float, seed: int) -> dict:
    hport, zport = free_port(), free_port()
    args = ["--ckpt", ckpt, "--http", f"127.0.0.1:{hport}", "--zenoh", "--zenoh-no-multicast",
            "--zenoh-listen", f"tcp/127.0.0.1:{zport}"]
    url = f"http://127.0.0.1:{hport}" if transport == "http" else f"zenoh:tcp/127.0.0.1:{zport}"
    srv = ServerProcess(args).start()
    box: dict = {}
    go = threading.Event()

    def chaos():
        go.wait()
        t_kill = time.monotonic()
        srv.kill()
        time.sleep(down_s)
        box["srv"] = ServerProcess(args).start()
        box["unready_s"] = time.monotonic() - t_kill

    th = threading.Thread(target=chaos)
    th.start()
    rng = np.random.default_rng(seed)
    with PolicyClient(url, seed=seed, retry_s=60, wait="block") as pc:
        obs_dim = int(pc.metadata["obs_dim"])
        pc.create(first_obs=rng.uniform(-1, 1, obs_dim).astype(np.float32))
        rtt = []
        for t in range(steps):
            if t == kill_at:
                go.set()
            pc.act(rng.uniform(-1, 1, obs_dim).astype(np.float32))
            rtt.append((pc.last_timing["rtt_ms"], pc.last_timing["recovered"]))
        th.join(120)
        (o,) = pc.outages
    box["srv"].stop()
    k = [i for i, (_, rec) in enumerate(rtt) if rec][0]
    return {
        "lost_s": o["seconds"], "unready_s": box["unready_s"], "client_s": o["seconds"] - box["unready_s"],
        "attempts": o["failed_attempts"], "recreated": o["session_recreated"],
        "rtt_before": statistics.median(r for r, _ in rtt[max(0, k - 20):k]),
        "rtt_after": statistics.median(r for r, _ in rtt[k + 1 : k + 21]),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--kill-at", type=int, default=40)
    p.add_argument("--down-s", type=float, default=1.0, help="seconds between the kill and the restart")
    p.add_argument("--transport", nargs="+", choices=("http", "zenoh"), default=["http", "zenoh"])
    p.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "relocate-rnrdp"))
    args = p.parse_args(argv)
    print(f"outage: kill -9 at act {args.kill_at}, restart after {args.down_s:g} s, {args.trials} trials, "
          f"{Path(args.ckpt).name}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    print(f"{'transport':>9} {'lost s':>7} {'unready s':>9} {'client s':>8} {'attempts':>8} {'re-created':>10} "
          f"{'rtt before ms':>13} {'rtt after ms':>12}")
    for tr in args.transport:
        rows = [trial(tr, args.ckpt, args.steps, args.kill_at, args.down_s, 500 + i) for i in range(args.trials)]
        med = {k: statistics.median(r[k] for r in rows) for k in ("lost_s", "unready_s", "client_s", "attempts", "rtt_before", "rtt_after")}
        print(f"{tr:>9} {med['lost_s']:7.2f} {med['unready_s']:9.2f} {med['client_s']:8.2f} {med['attempts']:8.0f} "
              f"{sum(r['recreated'] for r in rows):>5}/{len(rows):<4} {med['rtt_before']:13.2f} {med['rtt_after']:12.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
