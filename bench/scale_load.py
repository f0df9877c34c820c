"""Many closed-loop sessions against one server, driven from several processes.

Used by ``bench/bench_server.py`` (part 4, scale) and ``bench/gpu_check.sh``.  Each load
generator process drives its share of the sessions -- HTTP as asyncio tasks on raw
HTTP/1.1 keep-alive connections, Zenoh as one thread per session blocking on its querier
(one Zenoh session per process) -- creates them, says ``ready``, waits for ``go`` on stdin,
runs ``n`` acts per session (or, with ``rate_hz``, paced at that rate) and prints one JSON
line: its act latencies (ms) per session and the monotonic start and end of the measured
phase (CLOCK_MONOTONIC is system-wide on Linux, so the processes' clocks agree).

    python bench/scale_load.py '{"transport": "http", "url": "http://127.0.0.1:8000", ...}'
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time

import numpy as np

from rnrdp_client import wire
from rnrdp_client.protocol import key_session


def act_request(host: str, sid: str, obs, model: str, create: bool) -> bytes:
    """A raw HTTP/1.1 keep-alive act request with a msgpack body."""
    body = wire.encode({"obs": obs, "model": model, "create": create})
    return (f"POST /session/{sid}/act HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/msgpack\r\n"
            f"Accept: application/msgpack\r\nContent-Length: {len(body)}\r\n\r\n").encode() + body


async def http_roundtrip(reader, writer, req: bytes) -> None:
    """Send ``req`` and read its reply (which must be a 200) off the connection."""
    writer.write(req)
    head = await reader.readuntil(b"\r\n\r\n")
    if not head.startswith(b"HTTP/1.1 200"):
        raise RuntimeError(f"act failed: {head[:200]!r}")
    i = head.lower().index(b"content-length:")
    await reader.readexactly(int(head[i + 15 : head.index(b"\r\n", i)]))


async def _http_session(host: str, port: int, sid: str, obs, model: str, n: int, rate_hz: float, ready, go: asyncio.Event, lat: list):
    reader, writer = await asyncio.open_connection(host, port)

    def request(create: bool) -> bytes:
        return act_request(host, sid, obs, model, create)

    async def roundtrip(req: bytes) -> None:
        await http_roundtrip(reader, writer, req)

    await roundtrip(request(True))  # creates the session (and ladders, unless the server runs --init noise)
    ready()
    await go.wait()
    req = request(False)
    period = 1.0 / rate_hz if rate_hz else 0.0
    t_next = time.perf_counter()
    for _ in range(n):
        if period:
            await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
            t_next += period
        t = time.perf_counter()
        await roundtrip(req)
        lat.append((time.perf_counter() - t) * 1e3)
    writer.close()


def _run_http(spec: dict) -> dict:
    host, port = spec["url"].split("//")[1].split(":")
    ids, obs = spec["ids"], [np.asarray(o, np.float32) for o in spec["obs"]]
    lats = {sid: [] for sid in ids}

    async def main():
        go = asyncio.Event()
        n_ready = [0]

        def ready():
            n_ready[0] += 1

        tasks = [asyncio.create_task(_http_session(host, int(port), sid, obs[k % len(obs)], spec["model"], spec["n"],
                                                   spec.get("rate_hz", 0.0), ready, go, lats[sid])) for k, sid in enumerate(ids)]
        while n_ready[0] < len(ids):
            await asyncio.sleep(0.01)
            for t in tasks:
                if t.done() and t.exception():
                    raise t.exception()
        print("ready", flush=True)
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)
        t0 = time.monotonic()
        go.set()
        await asyncio.gather(*tasks)
        return t0, time.monotonic()

    t0, t1 = asyncio.run(main())
    return {"t0": t0, "t1": t1, "lat": lats}


def _run_zenoh(spec: dict) -> dict:
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    zs = zenoh.open(make_config(connect=[spec["url"]], multicast_scouting=False))
    ids, obs = spec["ids"], [np.asarray(o, np.float32) for o in spec["obs"]]
    lats = {sid: [] for sid in ids}
    barrier = threading.Barrier(len(ids) + 1)
    go = threading.Event()
    errors: list = []
    period = 1.0 / spec["rate_hz"] if spec.get("rate_hz") else 0.0

    def first(q, payload):
        for r in q.get(payload=payload):
            if r.ok is None:
                raise RuntimeError(f"zenoh act failed: {r.err.payload.to_bytes()[:200]!r}")
            return
        raise RuntimeError("zenoh act: no reply")

    def one(k: int, sid: str):
        try:
            q = zs.declare_querier(key_session(spec["model"], sid, "act", spec.get("prefix", "rnrdp")), timeout=120.0,
                                   consolidation=zenoh.ConsolidationMode.NONE)
            o = obs[k % len(obs)]
            first(q, wire.encode({"obs": o, "create": True}))
            barrier.wait()
            go.wait()
            payload = wire.encode({"obs": o, "create": False})
            t_next = time.perf_counter()
            for _ in range(spec["n"]):
                if period:
                    time.sleep(max(0.0, t_next - time.perf_counter()))
                    t_next += period
                t = time.perf_counter()
                first(q, payload)
                lats[sid].append((time.perf_counter() - t) * 1e3)
            q.undeclare()
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=one, args=(k, sid), daemon=True) for k, sid in enumerate(ids)]
    for t in threads:
        t.start()
    try:
        barrier.wait()
    except threading.BrokenBarrierError:
        raise errors[0] from None
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.monotonic()
    go.set()
    for t in threads:
        t.join()
    t1 = time.monotonic()
    zs.close()
    if errors:
        raise errors[0]
    return {"t0": t0, "t1": t1, "lat": lats}


def worker_main(spec_json: str) -> int:
    spec = json.loads(spec_json)
    out = _run_http(spec) if spec["transport"] == "http" else _run_zenoh(spec)
    print(json.dumps(out), flush=True)
    return 0


def run_load(transport: str, url: str, model: str, sessions: int, n: int, obs_pool, tag: str, procs: int = 1,
             rate_hz: float = 0.0, timeout_s: float = 600.0) -> dict:
    """``sessions`` closed-loop sessions (``rate_hz``: paced) of ``n`` acts each, split over
    ``procs`` load-generator processes started together; aggregate actions/s over the
    measured phase and the act latencies' percentiles (pooled, and the worst session's p99)."""
    procs = max(1, min(procs, sessions))
    ids = [f"{tag}-{i}" for i in range(sessions)]
    obs = [np.asarray(o).tolist() for o in obs_pool[:16]]
    children = []
    try:
        for k in range(procs):
            spec = {"transport": transport, "url": url, "model": model, "ids": ids[k::procs], "obs": obs, "n": n, "rate_hz": rate_hz}
            children.append(subprocess.Popen([sys.executable, __file__, json.dumps(spec)], stdin=subprocess.PIPE,
                                             stdout=subprocess.PIPE, text=True))
        for c in children:
            if c.stdout.readline().strip() != "ready":
                raise RuntimeError(f"a load generator failed to start its sessions (exit {c.wait(30)})")
        for c in children:  # "go" to all at once: their measured phases overlap
            c.stdin.write("go\n")
            c.stdin.flush()
        outs = []
        for c in children:
            line = c.stdout.readline()
            if c.wait(timeout_s) != 0 or not line:
                raise RuntimeError("a load generator failed")
            outs.append(json.loads(line))
    finally:
        for c in children:
            if c.poll() is None:
                c.kill()
                c.wait()
    t0, t1 = min(o["t0"] for o in outs), max(o["t1"] for o in outs)
    per_session = [v for o in outs for v in o["lat"].values()]
    pooled = np.concatenate([np.asarray(v) for v in per_session])
    return {
        "transport": transport, "sessions": sessions, "procs": procs, "acts": int(pooled.size), "seconds": t1 - t0,
        "actions_per_s": pooled.size / (t1 - t0), "p50_ms": float(np.percentile(pooled, 50)),
        "p99_ms": float(np.percentile(pooled, 99)),
        "worst_session_p99_ms": float(max(np.percentile(v, 99) for v in per_session)), "rate_hz": rate_hz,
    }


if __name__ == "__main__":
    raise SystemExit(worker_main(sys.argv[1]))
