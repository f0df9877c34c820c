"""The floor under the server's transport overhead on this machine: bare round trips with
no rnrdp code in them.

A responder process answers each request after a busy wait of D ms (standing in for the
forward) and the requester measures round trip minus D, median of N, for

* a raw TCP socket (Python, blocking ``recv``): the kernel's and the VM's wake-up cost;
* zenoh-python query/reply (a queryable answering in its callback, a querier with no
  consolidation), the requester waiting on a blocking ``recv`` (``wait="block"``) or
  polling ``try_recv`` (``wait="spin"``), as ``PolicyClient`` does.

D = 0 is a hot loop; D = 2 and 7 ms are the tiny and Relocate-sized forwards.  On a
virtual machine an idle vCPU halts and waking it is slow, so the longer the wait the
dearer the wake-ups; the rnrdp overhead in ``bench_server.py`` sits on top of these.

    .venv/bin/python bench/bench_transport_floor.py [--n 600]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time

from rnrdp_server.testing import free_port
from rnrdp_server.zenoh_transport import make_config

REPLY = b"x" * 300  # about an act reply
REQUEST = b"y" * 250  # about an act request


def _busy(seconds: float) -> None:
    t = time.perf_counter()
    while time.perf_counter() - t < seconds:
        pass


def responder(kind: str, port: int, delay_s: float) -> None:
    if kind == "tcp":
        srv = socket.socket()
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", port))
        srv.listen(1)
        print("ready", flush=True)
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while conn.recv(65536):
            _busy(delay_s)
            conn.sendall(REPLY)
        return
    import zenoh

    def cb(query) -> None:
        query.payload.to_bytes()
        _busy(delay_s)
        query.reply(query.key_expr, REPLY)
        query.drop()

    session = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    q = session.declare_queryable("floor/**", cb)  # noqa: F841 - kept alive
    print("ready", flush=True)
    sys.stdin.read()  # until the requester is done


def requester(kind: str, port: int, delay_s: float, n: int, wait: str) -> float:
    ts = []
    if kind == "tcp":
        c = socket.create_connection(("127.0.0.1", port))
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for _ in range(n):
            t = time.perf_counter()
            c.sendall(REQUEST)
            c.recv(65536)
            ts.append(time.perf_counter() - t - delay_s)
        c.close()
    else:
        import zenoh

        session = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
        time.sleep(0.5)  # routes
        q = session.declare_querier("floor/act", timeout=10, consolidation=zenoh.ConsolidationMode.NONE)
        for _ in range(n):
            t = time.perf_counter()
            h = q.get(payload=REQUEST)
            if wait == "spin":
                while (r := h.try_recv()) is None:
                    os.sched_yield()
            else:
                r = h.recv()
            r.ok.payload.to_bytes()
            ts.append(time.perf_counter() - t - delay_s)
        session.close()
    return statistics.median(ts[n // 10 :]) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=600, help="round trips per cell")
    ap.add_argument("--delays-ms", default="0,2,7")
    ap.add_argument("--_respond", nargs=3, metavar=("KIND", "PORT", "DELAY"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._respond:
        kind, port, delay = args._respond
        responder(kind, int(port), float(delay))
        return 0
    delays = [float(x) for x in args.delays_ms.split(",")]
    cells = [("tcp", "block"), ("zenoh", "block"), ("zenoh", "spin")]
    print(f"# round trip minus the responder's busy wait, median of {args.n}; ms (load {os.getloadavg()[0]:.2f})")
    print("transport     wait   " + "  ".join(f"D={d:g} ms" for d in delays))
    for kind, wait in cells:
        row = []
        for d in delays:
            port = free_port()
            resp = subprocess.Popen(
                [sys.executable, __file__, "--_respond", kind, str(port), str(d / 1e3)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            )
            try:
                assert resp.stdout.readline().strip() == "ready"
                row.append(requester(kind, port, d / 1e3, args.n, wait))
            finally:
                resp.stdin.close()
                try:
                    resp.wait(10)
                except subprocess.TimeoutExpired:
                    resp.kill()
        print(f"{kind:12s}  {wait:5s}  " + "  ".join(f"{v:8.3f}" for v in row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
