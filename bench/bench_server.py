"""Policy-server benchmark: transport overhead, cross-session batching, memory per session.

Everything is measured side by side in one run on this machine, against a real
``rnrdp-serve`` process, with a Relocate-sized RNR-DP model (f = 84, C_a = 30, obs 39,
down dims 64-128-256, random weights)::

    .venv/bin/python bench/bench_server.py            # ~1-2 minutes on 2 cores
    .venv/bin/python bench/bench_server.py --quick    # fewer samples

1. **Transport overhead** = median over iterations of (client-measured act latency
   (``PolicyClient``) - the in-process relay step (``policy.act`` on a B = 1 state, one
   intra-op thread, as the server runs it, in a process of its own) of the same
   iteration).  Each iteration runs a block of 16 in-process steps and of 16 acts per
   side, in random order, so background load hits the pair alike; the first 4 of each
   block are left out, so what is measured is a control loop's steady state.  Sides: HTTP and Zenoh, each with the client's default
   ``wait="auto"`` (poll, then sleep) and with ``wait="block"`` (sleep at once).  Targets:
   <= 1.0 ms over HTTP, <= 0.5 ms over Zenoh.  ``--bound`` adds sides that run no
   rnrdp code on the act path (``bench/zenoh_minimal_lane.py``: the real messages and
   the relay step, with Zenoh's default and its low-latency transport, and the default
   one waited for in ``recv``), measured the same way: the least a Python Zenoh act
   costs on this machine.  Each rnrdp side's "act - server" is printed as a ratio to its
   lane's (polling sides to the polling lane, ``-block`` sides to the ``recv`` lane;
   target <= 1.15).
2. **Batching**: aggregate actions/s of 32 concurrent closed-loop sessions vs one session
   alone, with the server's default settings, three alternating pairs per transport
   (median ratio); one load-generator process: HTTP as asyncio tasks on raw HTTP/1.1
   keep-alive connections, Zenoh as one thread per session blocking on its querier (one
   shared Zenoh session).  Target >= 2.5x.
4. **Scale** (``--skip scale`` leaves it out): 1, 32, 128 and 256 concurrent closed-loop
   sessions over HTTP and Zenoh against servers with ``--precision fp32``, ``bf16`` and
   ``auto`` side by side (``--max-batch 256``, ``--init noise`` so creating 256 sessions
   costs one NFE each, not 84; the steady state is the same), driven by several
   load-generator processes (``bench/scale_load.py``).  Prints actions/s, the ratio to one
   session on the fp32 server (targets: 32 sessions >= 3.5x, 128 >= 6x), p50 / p99 act
   latency beside the model's control period, the acts/s the same load generators reach
   against a near-no-op server (the tiny model), and the compute ceiling (in-process
   forwards, fp32 and bf16, cut into the server's shards).
3. **Memory per idle session** at f = 84: the server's per-session state bytes and its
   RSS growth over 500 sessions (a second server with ``--init noise`` so that creating
   them costs 1 NFE each; the state is the same size).  Target <= 64 KB.
"""

from __future__ import annotations

import os

# Like rnrdp-serve: idle OpenMP threads sleep (spinning teams starve each other on shared cores).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient, wire
from rnrdp_client.protocol import key_session
from rnrdp_server.testing import RELOCATE_SIZED, ServerProcess, end_child, free_port, make_checkpoint, metric



def med(xs) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


# -- 1. latency ----------------------------------------------------------------------------
SIDES = ("http", "zenoh", "http-block", "zenoh-block")  # the client's default wait ("auto"), then "block"
BOUND_PREFIX = "min-"  # --bound: bench/zenoh_minimal_lane.py, no rnrdp code on the act path


class MinimalLanes:
    """``--bound``: two :mod:`zenoh_minimal_lane` responders (default transport and
    low-latency transport) serving ``ckpt``, and client factories for them."""

    def __init__(self, ckpt_path: str):
        self.lanes = {}
        for side, extra in ((f"{BOUND_PREFIX}zenoh", []), (f"{BOUND_PREFIX}zenoh-ll", ["--lowlatency"])):
            port = free_port()
            proc = subprocess.Popen(
                [sys.executable, str(Path(__file__).with_name("zenoh_minimal_lane.py")), ckpt_path, str(port), *extra],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            )
            if proc.stdout.readline().strip() != "ready":
                raise SystemExit("a minimal Zenoh lane failed to start")
            self.lanes[side] = (proc, port, bool(extra))

    def clients(self) -> dict:
        """Side -> client factory: each lane polled for its reply, and the default
        transport's lane waited for in ``recv`` too (``min-zenoh-block``, the bound of the
        ``wait="block"`` sides)."""
        from zenoh_minimal_lane import MinimalClient

        out = {
            side: (lambda first, port=port, ll=ll: MinimalClient(port, "relocate", "bound", first, lowlatency=ll))
            for side, (_, port, ll) in self.lanes.items()
        }
        _, port, _ = self.lanes[f"{BOUND_PREFIX}zenoh"]
        out[f"{BOUND_PREFIX}zenoh-block"] = lambda first: MinimalClient(port, "relocate", "bound-block", first, wait="block")
        return out

    def close(self) -> None:
        for proc, _, _ in self.lanes.values():
            end_child(proc)


class StepProcess:
    """The in-process reference in a process of its own: a user's process running the policy
    itself, with no transport in it, rather than the load generator, which holds the
    benchmark's Zenoh sessions and HTTP connections (there the step runs 0-0.25 ms slower,
    which would flatter every overhead)."""

    def __init__(self, ckpt_path: str, pool_path: str):
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--_step", ckpt_path, pool_path],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        if self.proc.stdout.readline().strip() != "ready":
            raise SystemExit("the in-process reference failed to start")

    def block(self, start: int, n: int) -> list[float]:
        """``n`` relay steps (ms) on observations ``start, start + 1, ...`` of the pool."""
        self.proc.stdin.write(f"{start} {n}\n")
        self.proc.stdin.flush()
        return [float(x) for x in self.proc.stdout.readline().split()]

    def close(self) -> None:
        end_child(self.proc)


def timed_steps(policy, state, pool, start: int, n: int) -> list[float]:
    """``n`` in-process relay steps (``policy.act``, ms each) on observations ``start, start +
    1, ...`` of ``pool``; the caller holds ``torch.inference_mode``."""
    import torch

    ts = []
    for j in range(n):
        o = torch.from_numpy(pool[(start + j) % len(pool)][None])
        t = time.perf_counter()
        policy.act(state, o)
        ts.append((time.perf_counter() - t) * 1e3)
    return ts


def step_process_main(ckpt_path: str, pool_path: str) -> int:
    import torch

    from rnrdp.checkpoint import load_policy

    torch.set_num_threads(1)  # as the server runs a one-session forward
    policy = load_policy(ckpt_path)
    pool = np.load(pool_path, allow_pickle=False)
    st = policy.new_state(12345)
    with torch.inference_mode():
        policy.act(st, torch.from_numpy(pool[0][None]))  # ladder
        print("ready", flush=True)
        for line in sys.stdin:
            start, n = map(int, line.split())
            print(" ".join(f"{x:.6f}" for x in timed_steps(policy, st, pool, start, n)), flush=True)
    return 0


def measure_latency(
    ckpt_path: str, http_url: str, zenoh_url: str, model: str, iters: int, obs_pool, block: int = 6, drop: int = 1,
    bounds: dict | None = None,
) -> dict:
    """``iters`` iterations, each one block of ``block`` in-process relay steps and one
    block of acts per side (HTTP and Zenoh, each with ``wait="auto"`` and ``wait="block"``),
    in a random order.  A side's overhead is the median over iterations of (its block
    median - that iteration's in-process block median): blocks a fraction of a second apart
    see the same background load, which on a shared virtual machine swings the step time
    itself by 50% within seconds.  Blocks (not single acts) so that in-process and server
    forwards run equally often on caches warm with their own weights; the first ``drop``
    acts of every block are dropped (the steady state of a control loop, not the first
    act after another side's work).  The in-process steps run in a process of their own
    (:class:`StepProcess`); the same step in this load-generating process ("lg") is
    reported beside it.  ``bounds``: more sides, name -> a function making a client from
    the first observation (``--bound``: the minimal Zenoh lanes)."""
    import torch

    from rnrdp.checkpoint import load_policy

    pool_path = str(Path(ckpt_path).with_suffix(".obs.npy"))
    np.save(pool_path, np.stack(obs_pool))
    ref = StepProcess(ckpt_path, pool_path)
    policy = load_policy(ckpt_path)
    st = policy.new_state(12345)
    clients = {
        side: PolicyClient(http_url if side.startswith("http") else zenoh_url, model=model, seed=k,
                           wait="block" if side.endswith("block") else "auto")
        for k, side in enumerate(SIDES)
    }
    for side, make in (bounds or {}).items():
        clients[side] = make(obs_pool[0])  # laddered by its first act
    sides = tuple(clients)
    names = ("ip", "lg", *sides)
    rec: dict[str, list] = {k: [] for k in names}
    parts: dict[str, dict[str, list]] = {side: {"compute": [], "queue": [], "diff": [], "wire": []} for side in sides}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the server runs a one-session forward
    try:
        with torch.inference_mode():
            policy.act(st, torch.from_numpy(obs_pool[0][None]))  # ladder
            for side in SIDES:
                clients[side].act(obs_pool[0])
            warm = 2
            order = np.random.default_rng(7)
            for i in range(iters + warm):
                got: dict[str, list] = {}
                # a fresh random order every iteration: a block runs slower right after the
                # other process's forwards, and a fixed (even rotating) order hands that
                # penalty to the same side every time
                for side in [names[j] for j in order.permutation(len(names))]:
                    if side == "ip":
                        got[side] = ref.block(i * block, block)
                        continue
                    if side == "lg":
                        got[side] = timed_steps(policy, st, obs_pool, i * block, block)
                        continue
                    ts = got[side] = []
                    pc = clients[side]
                    for j in range(block):
                        pc.act(obs_pool[(i * block + j) % len(obs_pool)])
                        tm = pc.last_timing
                        ts.append(tm["rtt_ms"])
                        if i >= warm and j >= drop:
                            parts[side]["compute"].append(tm["compute_ms"])
                            parts[side]["queue"].append(tm["queue_ms"])
                            parts[side]["wire"].append(tm["rtt_ms"] - tm["compute_ms"] - tm["queue_ms"])
                if i < warm:
                    continue
                for k, v in got.items():
                    rec[k] += v[drop:]
                for side in sides:
                    parts[side]["diff"].append(med(got[side][drop:]) - med(got["ip"][drop:]))
    finally:
        torch.set_num_threads(threads)
        for pc in clients.values():
            pc.close()
        ref.close()
    out = {"iterations": iters, "block": block, "inprocess_step_ms": med(rec["ip"]), "loadgen_step_ms": med(rec["lg"]), "sides": list(sides)}
    for side in sides:
        out[side] = {
            "rtt_ms": med(rec[side]),
            "p90_ms": float(np.percentile(rec[side], 90)),
            "compute_ms": med(parts[side]["compute"]),
            "queue_ms": med(parts[side]["queue"]),
            "overhead_ms": med(parts[side]["diff"]),
            "overhead_ci95_ms": _median_ci(parts[side]["diff"]),
            "rtt_minus_server_ms": med(parts[side]["wire"]),
        }
    return out


def _median_ci(xs: list, reps: int = 2000) -> list:
    """95% bootstrap interval of the median."""
    rng = np.random.default_rng(0)
    a = np.asarray(xs)
    meds = np.median(a[rng.integers(0, len(a), (reps, len(a)))], axis=1)
    return [float(np.percentile(meds, 2.5)), float(np.percentile(meds, 97.5))]


def print_latency(m: dict, tag: str) -> None:
    print(f"  [{tag}]")
    print(f"    in-process relay step (policy.act, B=1, 1 thread, own process) : {m['inprocess_step_ms']:7.3f} ms"
          f"  (the same in the load generator: {m['loadgen_step_ms']:.3f} ms)")
    for side in m["sides"]:
        r = m[side]
        print(
            f"    {side:15s} act round trip                      : {r['rtt_ms']:7.3f} ms  (p90 {r['p90_ms']:.3f}; "
            f"server queue {r['queue_ms']:.3f}, compute {r['compute_ms']:.3f}; act - both {r['rtt_minus_server_ms']:.3f})"
        )
    for side in m["sides"]:
        target = 1.0 if side.startswith("http") else 0.5
        o, (lo, hi) = m[side]["overhead_ms"], m[side]["overhead_ci95_ms"]
        verdict = "(a bound, not rnrdp)" if side.startswith(BOUND_PREFIX) else f"target <= {target}  {'OK' if o <= target else 'MISSED'}"
        print(f"    {side:15s} overhead = act - in-process step   : {o:7.3f} ms  [95% CI {lo:.3f}, {hi:.3f}]   {verdict}")
    if m.get(f"{BOUND_PREFIX}zenoh"):
        print_lane_ratios(m)


def lane_of(side: str) -> str:
    """The minimal lane a side is held to: the polling lane for the default ``wait="auto"``
    (which polls), the lane waited for in ``recv`` for ``wait="block"``."""
    return f"{BOUND_PREFIX}zenoh-block" if side.endswith("-block") else f"{BOUND_PREFIX}zenoh"


def print_lane_ratios(m: dict) -> None:
    """``--bound``: each rnrdp side's cost against its lane's, as ratios.

    "act - server" (the round trip less the server's queue and compute) is the transport,
    the parsing and the checks: both sides start their queue time once the request is
    parsed.  "overhead" (act less the in-process step) also holds any difference between
    the forwards of the server and the reference process; where it is not positive on
    both sides it measures that difference, not the transport, and no ratio is printed."""
    for key, label in (("overhead_ms", "overhead"), ("rtt_minus_server_ms", "act - server")):
        for side in m["sides"]:
            if side.startswith(BOUND_PREFIX):
                continue
            lane = lane_of(side)
            mine, base = m[side][key], m[lane][key]
            ratio_of = f"{label} / {lane}'s"
            if mine <= 0 or base <= 0:
                print(f"    {side:15s} {ratio_of:32s} ({base:.3f} ms):    n/a   (forward {m[side]['compute_ms']:.3f} ms "
                      f"served, {m['inprocess_step_ms']:.3f} in process: their gap, not the transport)")
                continue
            r = mine / base
            m[side][f"{key.removesuffix('_ms')}_ratio_to_lane"] = r
            print(f"    {side:15s} {ratio_of:32s} ({base:.3f} ms): {r:6.2f}x   target <= 1.15  "
                  f"{'OK' if r <= 1.15 else 'MISSED'}")


def run_batching(http_url: str, zport: int, S: int, n1: int, nb: int, obs_pool, tag: str, pairs: int = 3) -> dict:
    """``pairs`` x (1 session alone, then S at once) over each transport, alternating, so
    both sides of a ratio see the same background; the ratio is the median over pairs.
    Batch sizes from /metrics."""
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    zs = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{zport}"], multicast_scouting=False))
    PolicyClient(f"zenoh:tcp/127.0.0.1:{zport}", model="relocate", timeout_s=10).close()  # routes settled
    out = {}
    try:
        for tr in ("http", "zenoh"):
            ones, manys, ratios, batch_sum, batch_n = [], [], [], 0.0, 0.0
            for p in range(pairs):
                snap = {}

                def mark(snap=snap):  # after laddering, before the measured phase
                    snap["m0"] = _batch_stats(http_url)

                t = f"{tag}{p}"
                if tr == "http":
                    one = asyncio.run(http_load(http_url, "relocate", 1, n1, obs_pool, f"{t}h1"))
                    many = asyncio.run(http_load(http_url, "relocate", S, nb, obs_pool, f"{t}h{S}", on_ready=mark))
                else:
                    one = zenoh_load(zs, "rnrdp", "relocate", 1, n1, obs_pool, f"{t}z1")
                    many = zenoh_load(zs, "rnrdp", "relocate", S, nb, obs_pool, f"{t}z{S}", on_ready=mark)
                m0, m1 = snap["m0"], _batch_stats(http_url)
                batch_sum += m1["sum"] - m0["sum"]
                batch_n += m1["count"] - m0["count"]
                ones.append(one["actions_per_s"])
                manys.append(many["actions_per_s"])
                ratios.append(many["actions_per_s"] / one["actions_per_s"])
            out[tr] = {
                "one_actions_per_s": ones,
                "many_actions_per_s": manys,
                "ratios": ratios,
                "ratio": med(ratios),
                "acts": {"one": n1, "many": S * nb},
                "mean_batch": batch_sum / batch_n if batch_n else float("nan"),
            }
    finally:
        zs.close()
    return out


def print_batching(out: dict, S: int) -> None:
    for tr in ("http", "zenoh"):
        o = out[tr]
        print(
            f"  {tr:5s}: 1 session {med(o['one_actions_per_s']):7.1f} act/s | {S} sessions {med(o['many_actions_per_s']):7.1f} act/s | "
            f"ratio {o['ratio']:.2f}x (pairs: {', '.join(f'{r:.2f}' for r in o['ratios'])})  target >= 2.5  "
            f"{'OK' if o['ratio'] >= 2.5 else 'MISSED'}  (mean batch {o['mean_batch']:.1f})"
        )


def compute_ceiling(ckpt_path: str, S: int, shards: int, precision: str = "fp32") -> dict:
    """Forward time at B=1 and at B=S cut into ``shards`` parallel single-threaded shards
    (the server's CPU policy): the best aggregate/single ratio the model itself allows on
    this CPU right now.  ``precision`` bf16: the B=S forwards in bf16 (rnrdp.precision),
    B=1 in fp32 (what ``--precision auto`` does on this CPU)."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from rnrdp.checkpoint import load_policy
    from rnrdp.precision import apply_precision

    policy = load_policy(ckpt_path)
    if precision == "bf16":
        apply_precision(policy, "bf16", S, check=False)
        policy.net.threshold = 2  # B=1 stays fp32
    threads = torch.get_num_threads()
    torch.set_num_threads(1)

    def fwd(st):
        with torch.inference_mode():
            policy.forward(st)

    def states(B):
        st = policy.new_state(list(range(B)))
        with torch.inference_mode():
            policy.observe(st, torch.zeros(B, policy.cfg.obs_dim))
        return st

    out = {}
    with ThreadPoolExecutor(max(1, shards)) as pool:
        one = [states(1)]
        parts = [states(len(range(S)[k::shards])) for k in range(shards)]
        for name, sts, reps in (("fwd_b1_ms", one, 40), ("fwd_bS_ms", parts, 8)):
            list(pool.map(fwd, sts))
            ts = []
            for _ in range(reps):
                t = time.perf_counter()
                list(pool.map(fwd, sts))
                ts.append((time.perf_counter() - t) * 1e3)
            out[name] = med(ts)
    torch.set_num_threads(threads)
    out["ratio"] = (S / out["fwd_bS_ms"]) / (1 / out["fwd_b1_ms"])
    return out


def precision_ceiling(ckpt_path: str, sizes: list[int], shards: int) -> dict:
    """:func:`compute_ceiling` in fp32 and bf16 for every size: ``{prec: {S: row}}``; empty
    on a CUDA machine, whose servers run on the GPU (``bench_relay_step.py --sweep --device
    cuda`` measures that)."""
    import torch

    if torch.cuda.is_available():
        return {}
    out = {}
    for prec in ("fp32", "bf16"):
        out[prec] = {}
        for S in sizes:
            out[prec][S] = compute_ceiling(ckpt_path, S, shards, precision=prec)
    return out


# -- 4. scale ------------------------------------------------------------------------------
SCALE_PRECISIONS = ("fp32", "bf16", "auto")


def _acts_for(S: int, total: int) -> int:
    """Acts per session so a load runs about ``total`` acts (at least 4 per session)."""
    return max(4, total // S)


def run_scale(ckpt: str, tiny: str, loads: list[int], precisions: list[str], procs: int, total: int, obs_pool, tiny_pool) -> dict:
    """Every load over both transports against one server per precision (one at a time:
    they would share the cores), then the load generators against the tiny model."""
    from scale_load import run_load

    def server(path: str, prec: str) -> tuple:
        zport = free_port()
        srv = ServerProcess(
            ["--ckpt", f"relocate={path}", "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen",
             f"tcp/127.0.0.1:{zport}", "--max-batch", str(max(loads)), "--init", "noise", "--precision", prec, "--log-level", "warning"],
            ready_timeout=300,  # auto's sweep runs up to B = max-batch in both precisions first
        ).start()
        return srv, f"tcp/127.0.0.1:{zport}"

    def meta(url: str) -> dict:
        import urllib.request

        return json.loads(urllib.request.urlopen(f"{url}/models/relocate", timeout=10).read())

    out: dict = {"loads": loads, "procs": procs, "runs": {}}
    for prec in precisions:
        srv, zurl = server(ckpt, prec)
        try:
            m = meta(srv.http)
            out["runs"][prec] = {"precision": m["precision"], "bf16_from_batch": m["bf16_from_batch"], "control_hz": m.get("control_hz")}
            for tr in ("http", "zenoh"):
                url = srv.http if tr == "http" else zurl
                for S in loads:
                    one = None
                    if S > 1:  # one session on the same server right before: the ratio's pair sees the same background
                        one = run_load(tr, url, "relocate", 1, max(8, total // 6), obs_pool, f"s{prec}{tr}{S}one")
                    r = run_load(tr, url, "relocate", S, _acts_for(S, total), obs_pool, f"s{prec}{tr}{S}", procs=1 if S <= 32 else procs)
                    r["adjacent_one_actions_per_s"] = one["actions_per_s"] if one else r["actions_per_s"]
                    out["runs"][prec][f"{tr}-{S}"] = r
                    print(f"    [{prec} server: {m['precision']}, bf16 from {m['bf16_from_batch']}] {tr:5s} {S:4d} sessions: "
                          f"{r['actions_per_s']:8.1f} act/s  p50 {r['p50_ms']:7.1f} ms  p99 {r['p99_ms']:7.1f} ms  ({r['procs']} load procs)", flush=True)
        finally:
            srv.stop()
    srv, zurl = server(tiny, "fp32")
    try:
        out["loadgen"] = {}
        for tr in ("http", "zenoh"):
            url = srv.http if tr == "http" else zurl
            r = run_load(tr, url, "relocate", max(loads), _acts_for(max(loads), 4 * total), tiny_pool, f"noop{tr}", procs=procs)
            out["loadgen"][tr] = r
    finally:
        srv.stop()
    return out


def print_scale(out: dict, ceiling: dict) -> None:
    from rnrdp.config import PolicyConfig

    loads, runs = out["loads"], out["runs"]
    hz = next((r["control_hz"] for r in runs.values() if r.get("control_hz")), None) or PolicyConfig.for_task("Relocate", "rnrdp").control_hz
    period = 1e3 / hz if hz else None
    base = {tr: runs["fp32"][f"{tr}-1"]["actions_per_s"] for tr in ("http", "zenoh")} if "fp32" in runs else None
    per = f"{period:.0f} ms" if period else "n/a"
    print(f"  'x adj. 1': to 1 session on the same server just before (the targets' ratio; a bf16 server's 1 session runs bf16 "
          f"at B=1, slower); 'x 1 fp32': to the fp32 server's 1-session load; control period {per} (Relocate, {hz:g} Hz)")
    print(f"  {'server':20s} {'transport':9s} {'sessions':>8s} {'act/s':>8s} {'x adj. 1':>8s} {'x 1 fp32':>8s} {'p50 ms':>8s} "
          f"{'p99 ms':>8s}  p99 vs period   target")
    for prec, run in runs.items():
        label = f"{prec} ({run['precision']}{', bf16 from ' + str(run['bf16_from_batch']) if run['bf16_from_batch'] else ''})"
        for tr in ("http", "zenoh"):
            for S in loads:
                r = run[f"{tr}-{S}"]
                ratio = r["actions_per_s"] / base[tr] if base else float("nan")
                adj = r["actions_per_s"] / r["adjacent_one_actions_per_s"]
                tgt = {32: 3.5, 128: 6.0}.get(S)
                verdict = f">= {tgt}x {'OK' if adj >= tgt else 'MISSED'}" if tgt else ""
                within = "" if not period else ("within" if r["p99_ms"] <= period else f"{r['p99_ms'] / period:.1f}x over")
                print(f"  {label:20s} {tr:9s} {S:8d} {r['actions_per_s']:8.1f} {adj:8.2f} {ratio:8.2f} {r['p50_ms']:8.1f} "
                      f"{r['p99_ms']:8.1f}  {within:14s} {verdict}")
    for tr, r in out.get("loadgen", {}).items():
        print(f"  load generators alone ({r['procs']} processes, {r['sessions']} sessions, {tr}) against a near-no-op server "
              f"(tiny model, f=8, 16-32-64): {r['actions_per_s']:.0f} act/s")
    for prec, rows in ceiling.items():
        print(f"  compute ceiling {prec}: " + "; ".join(
            f"B=1 {row['fwd_b1_ms']:.1f} ms, B={S} {row['fwd_bS_ms']:.0f} ms -> {row['ratio']:.2f}x" for S, row in rows.items()))


# -- 2. batching load generators -------------------------------------------------------------
async def _http_session(host: str, port: int, sid: str, obs: np.ndarray, model: str, n: int, ready: asyncio.Event, counts: list):
    from scale_load import act_request, http_roundtrip

    reader, writer = await asyncio.open_connection(host, port)

    def request(create: bool) -> bytes:
        return act_request(host, sid, obs, model, create)

    async def roundtrip(req: bytes) -> None:
        await http_roundtrip(reader, writer, req)

    await roundtrip(request(True))  # creates the session and ladders (f NFEs)
    counts.append(0)
    await ready.wait()
    req = request(False)
    for _ in range(n):
        await roundtrip(req)
    writer.close()


async def http_load(url: str, model: str, sessions: int, n: int, obs_pool, tag: str, on_ready=None) -> dict:
    host, port = url.split("//")[1].split(":")
    port = int(port)
    ready = asyncio.Event()
    counts: list = []
    tasks = [
        asyncio.create_task(_http_session(host, port, f"{tag}-{i}", obs_pool[i % len(obs_pool)], model, n, ready, counts))
        for i in range(sessions)
    ]
    while len(counts) < sessions:
        await asyncio.sleep(0.01)
    if on_ready is not None:
        on_ready()
    t0 = time.perf_counter()
    ready.set()
    await asyncio.gather(*tasks)
    dt = time.perf_counter() - t0
    return {"sessions": sessions, "acts": sessions * n, "seconds": dt, "actions_per_s": sessions * n / dt}


def zenoh_load(zsession, prefix: str, model: str, sessions: int, n: int, obs_pool, tag: str, on_ready=None) -> dict:
    """One thread per session, blocking on its querier's reply channel (Zenoh delivers to a
    blocking channel about a millisecond sooner than to a Python callback)."""
    import threading

    import zenoh

    barrier = threading.Barrier(sessions + 1)
    go = threading.Event()
    errors: list = []

    def first(q, payload):
        for r in q.get(payload=payload):
            if r.ok is None:
                raise RuntimeError(f"zenoh act failed: {r.err.payload.to_bytes()[:200]!r}")
            return r.ok.payload.to_bytes()
        raise RuntimeError("zenoh act: no reply")

    def one(i: int):
        try:
            sid = f"{tag}-{i}"
            q = zsession.declare_querier(key_session(model, sid, "act", prefix), timeout=60.0, consolidation=zenoh.ConsolidationMode.NONE)
            obs = obs_pool[i % len(obs_pool)]
            first(q, wire.encode({"obs": obs, "create": True}))  # creates and ladders
            barrier.wait()
            go.wait()
            payload = wire.encode({"obs": obs, "create": False})
            for _ in range(n):
                first(q, payload)
            q.undeclare()
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
            try:
                barrier.abort()
            except threading.BrokenBarrierError:
                pass

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(sessions)]
    for t in threads:
        t.start()
    barrier.wait()
    if on_ready is not None:
        on_ready()
    t0 = time.perf_counter()
    go.set()
    for t in threads:
        t.join()
    dt = time.perf_counter() - t0
    if errors:
        raise errors[0]
    return {"sessions": sessions, "acts": sessions * n, "seconds": dt, "actions_per_s": sessions * n / dt}


# -- 3. memory -----------------------------------------------------------------------------
async def _create_many(url: str, model: str, n: int, obs: np.ndarray, concurrency: int = 32, prefix: str = "mem") -> None:
    host, port = url.split("//")[1].split(":")
    sem = asyncio.Semaphore(concurrency)

    async def worker(ids):
        reader, writer = await asyncio.open_connection(host, int(port))
        for sid in ids:
            body = wire.encode({"obs": obs, "model": model})
            writer.write(
                f"POST /session/{sid}/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
                f"Content-Length: {len(body)}\r\n\r\n".encode()
                + body
            )
            head = await reader.readuntil(b"\r\n\r\n")
            if not head.startswith(b"HTTP/1.1 200"):
                raise RuntimeError(head[:200])
            i = head.lower().index(b"content-length:")
            await reader.readexactly(int(head[i + 15 : head.index(b"\r\n", i)]))
        writer.close()

    ids = [f"{prefix}-{i}" for i in range(n)]
    async with sem:
        await asyncio.gather(*(worker(ids[k::concurrency]) for k in range(concurrency)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer samples")
    ap.add_argument("--sessions", type=int, default=32)
    ap.add_argument("--iters", type=int, default=None, help="latency iterations (each: a block of acts per side)")
    ap.add_argument("--block", type=int, default=16, help="acts per side per iteration (default 16)")
    ap.add_argument("--drop", type=int, default=4, help="first acts of each block left out (default 4)")
    ap.add_argument("--batch-acts", type=int, default=None, help="acts per session in the batching runs")
    ap.add_argument("--mem-sessions", type=int, default=500)
    ap.add_argument("--max-wait-ms", type=float, default=None, help="server --max-wait-ms (default: the server's)")
    ap.add_argument("--throughput-wait-ms", type=float, default=0.0,
                    help="also measure batching on a second server with this --max-wait-ms (0: skip)")
    ap.add_argument("--bound", action="store_true",
                    help="also measure bench/zenoh_minimal_lane.py (no rnrdp code on the act path) beside the Relocate-sized sides")
    ap.add_argument("--runtime", default=None, help="the server's --runtime (default: the server's, torch)")
    ap.add_argument("--skip", default="", help="comma list of parts to skip: latency,batching,memory,scale")
    ap.add_argument("--scale-loads", default="1,32,128,256", help="part 4: concurrent sessions per load")
    ap.add_argument("--scale-precisions", default="fp32,bf16,auto", help="part 4: one server per --precision")
    ap.add_argument("--scale-acts", type=int, default=768, help="part 4: acts per load, about (split over its sessions)")
    ap.add_argument("--loadgen-procs", type=int, default=2, help="part 4: load-generator processes for loads above 32")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--_step", nargs=2, metavar=("CKPT", "POOL"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._step:
        return step_process_main(*args._step)
    iters = args.iters or (20 if args.quick else 60)
    batch_acts = args.batch_acts or (15 if args.quick else 30)
    skip = set(filter(None, args.skip.split(",")))

    import torch


    tmp = Path(tempfile.mkdtemp(prefix="rnrdp-bench-"))
    ckpt = make_checkpoint(tmp / "relocate.pt", "rnrdp", **RELOCATE_SIZED)
    tiny = make_checkpoint(tmp / "tiny.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=8)
    rng = np.random.default_rng(0)
    obs_pool = [rng.uniform(-1, 1, 39).astype(np.float32) for _ in range(64)]
    tiny_pool = [rng.uniform(-1, 1, 5).astype(np.float32) for _ in range(64)]
    results: dict = {
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__},
        "model": {"f": 84, "action_dim": 30, "obs_dim": 39, "down_dims": [64, 128, 256]},
    }
    zport = free_port()
    extra = ["--max-wait-ms", str(args.max_wait_ms)] if args.max_wait_ms is not None else []
    extra += ["--runtime", args.runtime] if args.runtime else []
    srv = ServerProcess(
        ["--ckpt", f"relocate={ckpt}", "--ckpt", f"tiny={tiny}", "--http", "127.0.0.1:0",
         "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         "--max-batch", str(max(32, args.sessions)), "--log-level", "warning", *extra]
    ).start()
    zurl = f"zenoh:tcp/127.0.0.1:{zport}"
    print(f"# server: {srv.ready_line}", flush=True)
    la = os.getloadavg()
    results["machine"]["loadavg_start"] = la
    print(f"# machine: {os.cpu_count()} CPUs, torch {torch.__version__} ({torch.get_num_threads()} threads), "
          f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} at start (other processes share these cores)", flush=True)
    try:
        if "latency" not in skip:
            results["latency"] = lat = {}
            print(f"\n## 1. transport overhead ({iters} iterations; each: a block of {args.block} in-process steps and of {args.block} "
                  f"acts per side, order random, the first {args.drop} of each block left out)")
            lanes = MinimalLanes(ckpt) if args.bound else None
            try:
                for label, mname, path in (("relocate", "relocate", ckpt), ("tiny", "tiny", tiny)):
                    pool = obs_pool if label == "relocate" else tiny_pool
                    bounds = lanes.clients() if lanes and label == "relocate" else None
                    lat[label] = m = measure_latency(path, srv.http, zurl, mname, iters, pool, args.block, args.drop, bounds)
                    print_latency(m, "Relocate-sized (f=84, 64-128-256)" if label == "relocate" else "tiny model (f=8, 16-32-64)")
            finally:
                if lanes:
                    lanes.close()
            sys.stdout.flush()

        if "batching" not in skip:
            S = args.sessions
            # the ceiling first: measured right after the batching load it once came out half as high
            ceiling = compute_ceiling(ckpt, S, shards=max(1, os.cpu_count() or 1))
            out = run_batching(srv.http, zport, S, batch_acts * 6, batch_acts, obs_pool, "d")
            results["batching"] = {"server_max_wait_ms": args.max_wait_ms, **out, "compute_ceiling": ceiling}
            wait_label = f"--max-wait-ms {args.max_wait_ms:g}" if args.max_wait_ms is not None else "defaults: --max-wait-ms 2, --max-wait-frac 0.15"
            print(f"\n## 2. batching: {S} concurrent closed-loop sessions vs 1 alone (one load-generator process; server {wait_label})")
            print_batching(out, S)
            print(
                f"  compute ceiling on this CPU now (in-process forwards, the server's policy: single-threaded shards, one per core): "
                f"B=1 {ceiling['fwd_b1_ms']:.2f} ms, B={S} {ceiling['fwd_bS_ms']:.1f} ms -> at most {ceiling['ratio']:.2f}x"
            )
            sys.stdout.flush()
            if args.throughput_wait_ms > 0:
                zport2 = free_port()
                srv2 = ServerProcess(
                    ["--ckpt", f"relocate={ckpt}", "--http", "127.0.0.1:0", "--zenoh", "--zenoh-listen", f"tcp/127.0.0.1:{zport2}",
                     "--max-batch", str(max(32, S)), "--log-level", "warning", "--max-wait-ms", str(args.throughput_wait_ms)]
                ).start()
                try:
                    out2 = run_batching(srv2.http, zport2, S, batch_acts * 6, batch_acts, obs_pool, "t")
                finally:
                    srv2.stop()
                results["batching_throughput"] = {"server_max_wait_ms": args.throughput_wait_ms, **out2}
                print(f"  same with the server tuned for throughput (--max-wait-ms {args.throughput_wait_ms:g}: closed loops merge into full batches):")
                print_batching(out2, S)
                sys.stdout.flush()
    finally:
        hist = _metrics_batch(srv.http) if srv.http else None
        srv.stop()
    if hist:
        results["batch_histogram"] = hist
        print(f"  server batch-size histogram (rnrdp_batch_size buckets, cumulative): {hist}")

    if "scale" not in skip:
        loads = [int(x) for x in args.scale_loads.split(",")]
        shards = max(1, os.cpu_count() or 1)
        print(f"\n## 4. scale: {', '.join(map(str, loads))} concurrent closed-loop sessions, servers --precision "
              f"{', '.join(args.scale_precisions.split(','))} (--max-batch {max(loads)}, --init noise), one at a time; "
              f"load average now {os.getloadavg()[0]:.2f}", flush=True)
        ceiling = precision_ceiling(ckpt, [x for x in loads if x > 1], shards)
        sc = run_scale(ckpt, tiny, loads, args.scale_precisions.split(","), args.loadgen_procs, args.scale_acts, obs_pool, tiny_pool)
        results["scale"] = {**sc, "compute_ceiling": ceiling, "loadavg_after": os.getloadavg()}
        print_scale(sc, ceiling)
        la = os.getloadavg()
        print(f"  load average after the scale runs: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
        sys.stdout.flush()

    if "memory" not in skip:
        msrv = ServerProcess(["--ckpt", f"relocate={ckpt}", "--http", "127.0.0.1:0", "--init", "noise", "--log-level", "warning"]).start()
        try:
            pid = msrv.proc.pid
            n = args.mem_sessions
            # Warm-up: forwards at every batch size 1..32 first.  The CPU conv backend caches
            # kernels per input shape, so RSS climbs to a plateau as batch sizes vary; that is
            # a per-server cost, not a per-session one.
            for k in range(1, 33):
                for rep in range(3):
                    asyncio.run(_create_many(msrv.http, "relocate", k, obs_pool[0], concurrency=k, prefix=f"warm{k}-{rep}"))
            settle = 3.0  # idle: the server's janitor trims the allocator every 2 s after churn
            time.sleep(settle)
            r0 = rss_kb(pid)
            t0 = time.perf_counter()
            asyncio.run(_create_many(msrv.http, "relocate", n, obs_pool[1], prefix="a"))
            dt = time.perf_counter() - t0
            time.sleep(settle)
            r1 = rss_kb(pid)
            asyncio.run(_create_many(msrv.http, "relocate", n, obs_pool[2], prefix="b"))
            time.sleep(settle)
            r2 = rss_kb(pid)
            with PolicyClient(msrv.http, model="relocate", session_id="a-0") as pc:
                info = pc.info()
                pc.delete_on_close = False
            per = (r1 - r0) * 1024 / n
            per2 = (r2 - r1) * 1024 / n
            mem = {
                "sessions": n,
                "state_bytes": info["state_bytes"],
                "rss_kb": [r0, r1, r2],
                "rss_growth_per_session_bytes": per,
                "rss_growth_per_session_next_bytes": per2,
                "create_seconds": dt,
            }
            before, after = r0, r1
            results["memory"] = mem
            print(f"\n## 3. memory per idle session (f=84, C_a=30; {args.mem_sessions} sessions)")
            print(f"  per-session state tensors (GET /session state_bytes): {mem['state_bytes'] / 1024:6.1f} KB")
            print(
                f"  server RSS growth per session, first {n}          : {per / 1024:6.1f} KB   target <= 64  "
                f"{'OK' if per <= 64 * 1024 else 'MISSED'}  (RSS {before} -> {after} kB)"
            )
            print(f"  server RSS growth per session, next {n}           : {per2 / 1024:6.1f} KB   (RSS -> {r2} kB)")
            both = (r2 - r0) * 1024 / (2 * n)
            mem["rss_growth_per_session_all_bytes"] = both
            print(
                f"  server RSS growth per session, all {2 * n}          : {both / 1024:6.1f} KB   target <= 64  "
                f"{'OK' if both <= 64 * 1024 else 'MISSED'}"
            )
        finally:
            msrv.stop()
    la = os.getloadavg()
    results["machine"]["loadavg_end"] = la
    print(f"\n# load average at the end: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def _batch_stats(url: str) -> dict:
    return {k: metric(url, f"rnrdp_batch_size_{k}", model="relocate") for k in ("sum", "count")}


def _metrics_batch(url: str) -> dict | None:
    import urllib.request

    try:
        text = urllib.request.urlopen(f"{url}/metrics", timeout=5).read().decode()
    except OSError:
        return None
    out = {}
    for line in text.splitlines():
        if line.startswith("rnrdp_batch_size_bucket") and 'model="relocate"' in line:
            le = line.split('le="')[1].split('"')[0]
            out[le] = float(line.rsplit(" ", 1)[1])
    return out


if __name__ == "__main__":
    raise SystemExit(main())
