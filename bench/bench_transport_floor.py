"""The floor under the server's transport overhead on this machine: bare round trips with
no rnrdp code in them.

A responder process answers each request after a stand-in for the forward and the
requester measures round trip minus that stand-in's own duration (the responder times it
and sends it back), median of N, for

* a raw TCP socket (Python, blocking ``recv``): the kernel's and the VM's wake-up cost;
* zenoh-python query/reply (a queryable answering in its callback, a querier with no
  consolidation), the requester waiting on a blocking ``recv`` (``wait="block"``) or
  polling ``try_recv`` (``wait="spin"``), as ``PolicyClient`` does.

The stand-ins: a busy wait of D ms (D = 0 is a hot loop; 2 and 7 ms are the tiny and
Relocate-sized forwards), and ``fwd``: a real forward of the Relocate-sized model.  On a
virtual machine an idle vCPU halts and waking it is slow, so the longer the wait the
dearer the wake-ups; a real forward also leaves the caches cold for the reply path,
which a busy wait does not.  The rnrdp overhead in ``bench_server.py`` sits on top of
the ``fwd`` column.

    .venv/bin/python bench/bench_transport_floor.py [--n 600] [--delays-ms 0,2,7,fwd]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time

from rnrdp_server.testing import RELOCATE_SIZED, end_child, free_port, make_checkpoint
from rnrdp_server.zenoh_transport import make_config

REPLY = b"x" * 292  # about an act reply, with the 8-byte duration in front
REQUEST = b"y" * 250  # about an act request


def _stand_in(delay: str):
    """A function doing the responder's work and returning its duration in seconds."""
    if delay != "fwd":
        seconds = float(delay) / 1e3

        def busy() -> float:
            t = time.perf_counter()
            while time.perf_counter() - t < seconds:
                pass
            return time.perf_counter() - t

        return busy
    import torch

    from rnrdp.checkpoint import load_policy

    torch.set_num_threads(1)  # as the server runs a one-session forward
    with tempfile.TemporaryDirectory() as d:
        policy = load_policy(make_checkpoint(f"{d}/relocate.pt", **RELOCATE_SIZED))
    state = policy.new_state(0)
    with torch.inference_mode():
        policy.observe(state, torch.zeros(1, RELOCATE_SIZED["obs_dim"]))

    def forward() -> float:
        t = time.perf_counter()
        with torch.inference_mode():
            policy.forward(state)
        return time.perf_counter() - t

    forward()
    return forward


def _reply(seconds: float) -> bytes:
    return struct.pack("<d", seconds) + REPLY


def _took(reply: bytes) -> float:
    return struct.unpack_from("<d", reply)[0]


def responder(kind: str, port: int, delay: str) -> None:
    work = _stand_in(delay)
    if kind == "tcp":
        srv = socket.socket()
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", port))
        srv.listen(1)
        print("ready", flush=True)
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while conn.recv(65536):
            conn.sendall(_reply(work()))
        return
    import zenoh

    def cb(query) -> None:
        query.payload.to_bytes()
        query.reply(query.key_expr, _reply(work()))
        query.drop()

    session = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    q = session.declare_queryable("floor/**", cb)  # noqa: F841 - kept alive
    print("ready", flush=True)
    sys.stdin.read()  # until the requester is done


def requester(kind: str, port: int, n: int, wait: str) -> float:
    ts = []
    if kind == "tcp":
        c = socket.create_connection(("127.0.0.1", port))
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for _ in range(n):
            t = time.perf_counter()
            c.sendall(REQUEST)
            data = c.recv(65536)
            ts.append(time.perf_counter() - t - _took(data))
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
            data = r.ok.payload.to_bytes()
            ts.append(time.perf_counter() - t - _took(data))
        session.close()
    return statistics.median(ts[n // 10 :]) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=600, help="round trips per cell")
    ap.add_argument("--delays-ms", default="0,2,7,fwd", help="busy waits in ms, and fwd: a Relocate-sized forward")
    ap.add_argument("--_respond", nargs=3, metavar=("KIND", "PORT", "DELAY"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._respond:
        kind, port, delay = args._respond
        responder(kind, int(port), delay)
        return 0
    delays = args.delays_ms.split(",")
    cells = [("tcp", "block"), ("zenoh", "block"), ("zenoh", "spin")]
    print(f"# round trip minus the responder's own work, median of {args.n}; ms (load {os.getloadavg()[0]:.2f})")
    print("transport     wait   " + "  ".join(f"{'D=' + d + ' ms' if d != 'fwd' else 'forward':>8s}" for d in delays))
    for kind, wait in cells:
        row = []
        for d in delays:
            port = free_port()
            resp = subprocess.Popen(
                [sys.executable, __file__, "--_respond", kind, str(port), d],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            )
            try:
                assert resp.stdout.readline().strip() == "ready"
                row.append(requester(kind, port, args.n, wait))
            finally:
                end_child(resp)
        print(f"{kind:12s}  {wait:5s}  " + "  ".join(f"{v:8.3f}" for v in row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
