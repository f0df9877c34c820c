"""What API keys and the input bounds cost per act, measured side by side.

1. **In process**, per call (median of many): the key lookup (``KeyRing.owner``: a SHA-256
   and a constant-time compare against every key) with 1 and 100 keys, the nesting check
   of a decoded act message, and entering/leaving the body-read deadline
   (``asyncio.timeout``) around an already-arrived body.
2. **End to end**: real ``rnrdp-serve`` processes with the same tiny Diffusion Policy
   (DDIM-8, ``T_a = 8``: 7 of 8 acts pop a queued action and run no forward, so their round
   trip is the transport and the checks), one open and one with ``--api-keys`` (100 keys),
   acts of one ``PolicyClient`` per server in alternating blocks, HTTP and Zenoh; median
   round trip of the forward-free acts per side and the difference to the open server.  ``--before PYTHONPATH`` adds a third, open server run with that
   ``PYTHONPATH`` (e.g. ``""`` for the installed checkout, a tree from before these
   checks), to see what the bounds cost.

::

    .venv/bin/python bench/bench_auth.py            # about a minute on 2 cores
    .venv/bin/python bench/bench_auth.py --quick
    .venv/bin/python bench/bench_auth.py --before ""
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient, list_models, wire
from rnrdp_server.auth import KeyRing
from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint


def med(xs) -> float:
    return float(statistics.median(xs))


def per_call_us(fn, n: int) -> float:
    """Median over 9 rounds of the mean time of ``n`` calls, in microseconds."""
    rounds = []
    for _ in range(9):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        rounds.append((time.perf_counter() - t0) / n * 1e6)
    return med(rounds)


def in_process(d: Path, n: int) -> None:
    rings = {}
    for k in (1, 100):
        path = d / f"keys{k}"
        path.write_text("".join(f"client{i}:key-{i:04d}-0123456789abcdef\n" for i in range(k)))
        path.chmod(0o600)
        rings[k] = KeyRing(str(path))
    last = f"key-{99:04d}-0123456789abcdef"
    msg = wire.decode(wire.encode({"obs": np.zeros(39, np.float32), "model": "relocate-rnrdp", "create": False}))

    async def deadlines(k: int, with_timeout: bool) -> float:
        t0 = time.perf_counter()
        for _ in range(k):
            if with_timeout:
                async with asyncio.timeout(10.0):
                    await asyncio.sleep(0)
            else:
                await asyncio.sleep(0)
        return (time.perf_counter() - t0) / k * 1e6

    loop = asyncio.new_event_loop()
    t_deadline = med([loop.run_until_complete(deadlines(n, True)) for _ in range(9)])
    t_bare = med([loop.run_until_complete(deadlines(n, False)) for _ in range(9)])
    loop.close()
    print("in process, per call (median of 9 rounds):")
    print(f"  key lookup, 1 key        {per_call_us(lambda: rings[1].owner('key-0000-0123456789abcdef'), n):7.2f} us")
    print(f"  key lookup, 100 keys     {per_call_us(lambda: rings[100].owner(last), n):7.2f} us")
    print(f"  nesting check, act msg   {per_call_us(lambda: wire.check_depth(msg), n):7.2f} us")
    print(f"  body deadline (timeout)  {t_deadline - t_bare:7.2f} us  (an await with it - without)")


def end_to_end(d: Path, iters: int, block: int, before: str | None) -> None:
    ckpt = make_checkpoint(d / "tiny.pt", "dp", obs_dim=39, action_dim=30, action_horizon=8) + ":ddim8"
    keys = d / "keys"
    keys.write_text("".join(f"client{i}:key-{i:04d}-0123456789abcdef\n" for i in range(100)))
    keys.chmod(0o600)
    servers = {}
    sides = [("open", [], None), ("keys", ["--api-keys", str(keys)], None)]
    if before is not None:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        if before:
            env["PYTHONPATH"] = before
        sides.append(("before", [], env))
    for side, extra, env in sides:
        zport = free_port()
        srv = ServerProcess(["--ckpt", ckpt, "--http", "127.0.0.1:0", "--torch-threads", "1", "--zenoh",
                             "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}", *extra], env=env).start()
        srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
        servers[side] = srv
    key = "key-0099-0123456789abcdef"
    try:
        for transport in ("http", "zenoh"):
            clients = {}
            for side, srv in servers.items():
                url = srv.http if transport == "http" else srv.zenoh
                k = key if side == "keys" else None
                list_models(url, api_key=k)
                clients[side] = PolicyClient(url, api_key=k, seed=0)
                clients[side].create(first_obs=np.zeros(39, np.float32))
            rtt = {side: [] for side in clients}
            obs = np.random.default_rng(0).uniform(-1, 1, (block, 39)).astype(np.float32)
            for it in range(iters):
                order = list(clients)
                order = order[it % len(order):] + order[:it % len(order)]  # every side goes first in turn
                for side in order:
                    pc = clients[side]
                    for i in range(block):
                        pc.act(obs[i])
                        if i >= 2 and pc.last_timing["nfe"] == 0:  # transport and checks only
                            rtt[side].append(pc.last_timing["rtt_ms"])
            for pc in clients.values():
                pc.close()
            o = med(rtt["open"])
            parts = [f"open {o:.3f} ms"]
            for side in clients:
                if side != "open":
                    m = med(rtt[side])
                    parts.append(f"{side} {m:.3f} ms ({m - o:+.3f} ms, ratio {m / o:.3f})")
            print(f"{transport:5s} act round trip, median of {len(rtt['open'])} per side: " + "; ".join(parts))
    finally:
        for srv in servers.values():
            srv.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--before", default=None, metavar="PYTHONPATH",
                    help="also time an open server run with this PYTHONPATH ('' = none: the installed checkout)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-auth-") as tmp:
        d = Path(tmp)
        in_process(d, 2000 if args.quick else 20000)
        end_to_end(d, 15 if args.quick else 60, 16, args.before)


if __name__ == "__main__":
    main()
