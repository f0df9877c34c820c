"""Soak: N closed-loop sessions against one real ``rnrdp-serve`` for M minutes.

::

    .venv/bin/python bench/soak.py                                # 16 sessions, 2 minutes, HTTP
    .venv/bin/python bench/soak.py --sessions 16 --minutes 5 --transport zenoh --json runs/soak.json

Every session is a ``PolicyClient`` on a thread of its own (``wait="block"``, so the
load generator takes no spinning core from the server), laddered once and then acting
without pause on random observations.  Per interval (``--interval-s``, a minute by
default) it prints acts/s, the client's round trip p50/p99, the server's own
``compute_ms`` / ``queue_ms`` p50 and mean batch, the server's RSS and CPU time per act,
and what the rest of the machine did meanwhile: the load average, the share of CPU
time taken by processes other than the server and this load generator, and the VM's
steal time.  The last lines compare the last interval with the first.

Why those columns: on a shared machine a throughput drop can come from the server (more
CPU per act, a growing table, a fragmenting heap: CPU per act and RSS rise), from the
schedule (smaller batches, longer queues), or from someone else taking the cores (CPU
per act flat, the other processes' share and steal up).  The table tells them apart.
Samples are kept in preallocated numpy arrays, so the load generator's own garbage
collector never walks a growing list of tuples.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient, RnrdpError
from rnrdp_server.testing import ServerProcess, free_port

ROOT = Path(__file__).resolve().parents[1]
TICK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds."""
    parts = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / TICK


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def machine_jiffies() -> tuple[int, int, int]:
    """(busy, total, steal) jiffies of the whole machine, from /proc/stat."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + v[4]  # idle + iowait
    steal = v[7] if len(v) > 7 else 0
    total = sum(v[:8])
    return total - idle - steal, total, steal


class Recorder:
    """One session's samples: (finish time, rtt ms, compute ms, queue ms, batch)."""

    def __init__(self, cap: int):
        self.buf = np.zeros((cap, 5), np.float64)
        self.n = 0

    def add(self, t: float, rtt: float, comp, queue, batch) -> None:
        if self.n < len(self.buf):
            self.buf[self.n] = (t, rtt, comp if comp is not None else np.nan,
                                queue if queue is not None else np.nan, batch if batch is not None else np.nan)
            self.n += 1


def drive(server: str, model: str, seed: int, obs_dim: int, end: list, rec: Recorder, errors: list, start: threading.Barrier) -> None:
    """One closed loop until ``end[0]`` (perf_counter, set before ``start`` lets it go)."""
    rng = np.random.default_rng(seed)
    pool = rng.uniform(-1, 1, (256, obs_dim)).astype(np.float32)
    try:
        with PolicyClient(server, model=model, seed=seed, wait="block", timeout_s=30) as pc:
            pc.create(first_obs=pool[0])
            start.wait()
            i = 0
            while True:
                now = time.perf_counter()
                if now >= end[0]:  # read every time: main sets it just after the barrier
                    return
                pc.act(pool[i % len(pool)])
                tm = pc.last_timing
                rec.add(time.perf_counter(), tm["rtt_ms"], tm.get("compute_ms"), tm.get("queue_ms"), tm.get("batch"))
                i += 1
    except (RnrdpError, threading.BrokenBarrierError) as e:
        errors.append(f"session {seed}: {type(e).__name__}: {e}")


def monitor(pid: int, t0: float, t_end: float, every: float, out: list) -> None:
    """Snapshots of the server, this process and the machine every ``every`` s."""
    me = os.getpid()
    while True:
        now = time.perf_counter()
        busy, total, steal = machine_jiffies()
        out.append(dict(t=now - t0, server_cpu=proc_cpu_s(pid), client_cpu=proc_cpu_s(me), rss=rss_mb(pid),
                        busy=busy, total=total, steal=steal, load1=os.getloadavg()[0]))
        if now >= t_end:
            return
        time.sleep(min(every, max(0.0, t_end - now) + 0.01))


def _at(snaps: list, t: float) -> dict:
    return min(snaps, key=lambda s: abs(s["t"] - t))


def intervals(recs: list[Recorder], snaps: list, t0: float, seconds: float, every: float) -> list[dict]:
    data = np.concatenate([r.buf[: r.n] for r in recs]) if recs else np.zeros((0, 5))
    data[:, 0] -= t0
    ncores = os.cpu_count() or 1
    rows = []
    k = 0
    while k * every < seconds - 1e-6:
        a, b = k * every, min((k + 1) * every, seconds)
        d = data[(data[:, 0] >= a) & (data[:, 0] < b)]
        sa, sb = _at(snaps, a), _at(snaps, b)
        jt = max(1, sb["total"] - sa["total"])
        scpu = sb["server_cpu"] - sa["server_cpu"]
        ccpu = sb["client_cpu"] - sa["client_cpu"]
        span = max(1e-9, sb["t"] - sa["t"])
        busy_all = (sb["busy"] - sa["busy"]) / jt * ncores  # cores busy, whole machine
        others = max(0.0, busy_all - (scpu + ccpu) / span)
        n = len(d)
        rows.append(dict(
            start_s=a, acts=n, acts_per_s=n / (b - a),
            rtt_p50=float(np.percentile(d[:, 1], 50)) if n else float("nan"),
            rtt_p99=float(np.percentile(d[:, 1], 99)) if n else float("nan"),
            compute_p50=float(np.nanmedian(d[:, 2])) if n else float("nan"),
            queue_p50=float(np.nanmedian(d[:, 3])) if n else float("nan"),
            batch_mean=float(np.nanmean(d[:, 4])) if n else float("nan"),
            server_rss_mb=sb["rss"],
            server_cpu_ms_per_act=scpu / n * 1e3 if n else float("nan"),
            server_cores=scpu / span, client_cores=ccpu / span, other_cores=others,
            steal_pct=(sb["steal"] - sa["steal"]) / jt * 100, load1=sb["load1"],
        ))
        k += 1
    return rows


def print_rows(rows: list[dict], every: float) -> None:
    unit = "min" if every == 60 else f"x{every:g}s"
    print(f"{unit:>4} {'acts/s':>7} {'p50 ms':>7} {'p99 ms':>7} {'comp50':>7} {'queue50':>7} {'batch':>6} "
          f"{'RSS MB':>7} {'cpu ms/act':>10} {'server':>6} {'client':>6} {'others':>6} {'steal%':>6} {'load1':>5}")
    for i, r in enumerate(rows):
        print(f"{i + 1:>4} {r['acts_per_s']:7.1f} {r['rtt_p50']:7.2f} {r['rtt_p99']:7.2f} {r['compute_p50']:7.2f} "
              f"{r['queue_p50']:7.2f} {r['batch_mean']:6.2f} {r['server_rss_mb']:7.1f} {r['server_cpu_ms_per_act']:10.3f} "
              f"{r['server_cores']:6.2f} {r['client_cores']:6.2f} {r['other_cores']:6.2f} {r['steal_pct']:6.1f} {r['load1']:5.2f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=16)
    p.add_argument("--minutes", type=float, default=2.0)
    p.add_argument("--interval-s", type=float, default=60.0, help="length of one row (default a minute)")
    p.add_argument("--transport", choices=("http", "zenoh"), default="http")
    p.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "relocate-rnrdp"))
    p.add_argument("--server-arg", action="append", default=[], help="extra rnrdp-serve argument (repeatable)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the rows and settings here")
    p.add_argument("--hog-at-s", type=float, default=None, metavar="T",
                   help="a controlled interference: from T s into the run to its end, --hog-procs busy-loop processes "
                        "compete for the cores (to check that the table tells a noisy neighbour from a server drift)")
    p.add_argument("--hog-procs", type=int, default=1)
    args = p.parse_args(argv)
    if args.sessions < 1 or args.minutes <= 0 or args.interval_s <= 0:
        p.error("--sessions, --minutes and --interval-s must be positive")
    seconds = args.minutes * 60
    zport = free_port()
    srv_args = ["--ckpt", args.ckpt, "--http", "127.0.0.1:0", "--max-sessions", str(max(100, 4 * args.sessions)),
                "--session-ttl-s", str(seconds + 600), *args.server_arg]
    if args.transport == "zenoh":
        srv_args += ["--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}"]
    with ServerProcess(srv_args) as srv:
        url = srv.http if args.transport == "http" else f"zenoh:tcp/127.0.0.1:{zport}"
        with PolicyClient(url, timeout_s=30) as probe:
            model, obs_dim = probe.model, int(probe.metadata["obs_dim"])
        cap = int(seconds * 2000 / args.sessions) + 1000  # far above what 2 cores can do
        recs = [Recorder(cap) for _ in range(args.sessions)]
        errors: list[str] = []
        start = threading.Barrier(args.sessions + 1, timeout=120)
        end = [float("inf")]
        threads = [threading.Thread(target=drive, args=(url, model, 1000 + i, obs_dim, end, recs[i], errors, start), daemon=True)
                   for i in range(args.sessions)]
        for th in threads:
            th.start()
        # every session ladders first; the clock starts when the last one is ready
        start.wait()
        t0 = time.perf_counter()
        end[0] = t_end = t0 + seconds
        snaps: list = []
        mon = threading.Thread(target=monitor, args=(srv.proc.pid, t0, t_end, 5.0, snaps), daemon=True)
        mon.start()
        hogs = []
        if args.hog_at_s is not None:
            time.sleep(max(0.0, args.hog_at_s))
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hog_procs)]
        try:
            for th in threads:
                th.join(seconds + 60)
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        mon.join(30)
        rows = intervals(recs, snaps, t0, seconds, args.interval_s)
    hog = f"; {args.hog_procs} busy-loop process(es) from {args.hog_at_s:g} s" if args.hog_at_s is not None else ""
    print(f"soak: {args.sessions} sessions, {args.minutes:g} min, {args.transport}, {Path(args.ckpt).name}, "
          f"{os.cpu_count()} cores; {sum(r['acts'] for r in rows)} acts, {len(errors)} errors{hog}")
    print_rows(rows, args.interval_s)
    if len(rows) >= 2 and rows[0]["acts"] and rows[-1]["acts"]:
        f, last = rows[0], rows[-1]
        print(f"last/first: throughput {last['acts_per_s'] / f['acts_per_s']:.2f}x, p50 {last['rtt_p50'] / f['rtt_p50']:.2f}x, "
              f"p99 {last['rtt_p99'] / f['rtt_p99']:.2f}x, server cpu/act {last['server_cpu_ms_per_act'] / f['server_cpu_ms_per_act']:.2f}x, "
              f"compute p50 {last['compute_p50'] / f['compute_p50']:.2f}x, RSS {f['server_rss_mb']:.0f} -> {last['server_rss_mb']:.0f} MB")
    for e in errors[:5]:
        print("error:", e)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"settings": vars(args), "rows": rows, "errors": errors}, indent=1))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
