"""The least a Python Zenoh act can cost here: a bound for ``bench_server.py --bound``.

A responder process answers ``<prefix>/<model>/session/<id>/act`` queries for one session
with nothing but the work an act cannot skip: ``msgpack`` decode of the real request, the
relay step (``observe``, one forward, ``pop_action``) and ``msgpack`` encode of the real
reply, sent from the queryable's callback.  No id, shape, dtype or finiteness checks, no
session table, no locks, no batching, no metrics.  :class:`MinimalClient` is its
requester: one cached querier, the request built in place, ``try_recv`` polled with
``sched_yield`` between polls.

It is a measuring instrument, not a server: it trusts every byte it gets.  The gap
between ``rnrdp-serve`` with ``PolicyClient`` and this pair is what all of rnrdp's own
code on the Zenoh act path costs; what this pair itself costs over the in-process step
is zenoh-python's, msgpack's and the machine's.

``--lowlatency`` opens both ends with Zenoh's low-latency unicast transport (QoS off).
That transport drops any message larger than one batch (64 KiB) and the link with it
(checked with zenoh 1.10.2: a 100 KB reply was never delivered and later small queries
on the link went unanswered), so ``rnrdp-serve`` does not offer it; it appears here to
bound what it could save.

    .venv/bin/python bench/zenoh_minimal_lane.py CKPT PORT [--lowlatency]   (prints "ready")
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import msgpack
import numpy as np

LOWLATENCY = {"transport/unicast/qos/enabled": "false", "transport/unicast/lowlatency": "true"}


def _config(endpoint: str, listen: bool, lowlatency: bool):
    from rnrdp_server.zenoh_transport import make_config

    conf = make_config(**({"listen": [endpoint]} if listen else {"connect": [endpoint]}), multicast_scouting=False)
    if lowlatency:
        for k, v in LOWLATENCY.items():
            conf.insert_json5(k, v)
    return conf


def _ndarray(a: np.ndarray) -> dict:
    return {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def payload_of(obs: np.ndarray) -> bytes:
    """An act request: ``{"obs": ndarray}``."""
    return msgpack.packb({"obs": _ndarray(np.ascontiguousarray(obs, np.float32))})


def serve(ckpt: str, port: int, model: str, prefix: str, lowlatency: bool) -> None:
    import torch
    import zenoh

    from rnrdp.checkpoint import load_policy

    torch.set_num_threads(1)  # as rnrdp-serve runs a one-session forward
    policy = load_policy(ckpt)
    base = f"{prefix}/{model}/session/"
    sessions: dict[str, list] = {}  # id -> [state, step]

    def act(query) -> None:
        sid = str(query.key_expr)[len(base) :].partition("/")[0]
        obs = np.frombuffer(msgpack.unpackb(query.payload.to_bytes())["obs"]["data"], np.float32).copy()  # as rnrdp copies
        o = torch.from_numpy(obs)[None]
        # queue_ms starts where rnrdp-serve's does: with the request parsed and handed to the
        # model, so "act - server" counts each side's parsing (and rnrdp's checks) alike
        t0 = time.perf_counter()
        with torch.inference_mode():
            entry = sessions.get(sid)
            if entry is None:  # laddering, once
                entry = sessions[sid] = [policy.new_state(0), 0]
                t1 = time.perf_counter()
                a, nfe = policy.act(entry[0], o)
                nfe = int(nfe[0])
            else:
                st = entry[0]
                policy.observe(st, o)
                t1 = time.perf_counter()
                policy.forward(st)
                a, nfe = policy.pop_action(st), 1
        t2 = time.perf_counter()
        step, entry[1] = entry[1], entry[1] + 1
        body = {
            "session_id": sid, "model": model, "action": _ndarray(a[0].numpy()), "step": step, "nfe": nfe,
            "timing": {"queue_ms": (t1 - t0) * 1e3, "compute_ms": (t2 - t1) * 1e3, "batch": 1},
        }
        query.reply(query.key_expr, msgpack.packb(body))
        query.drop()

    session = zenoh.open(_config(f"tcp/127.0.0.1:{port}", True, lowlatency))
    q = session.declare_queryable(f"{base}*/act", act)  # noqa: F841 - kept alive
    print("ready", flush=True)
    sys.stdin.read()  # until the benchmark is done
    session.close()


class MinimalClient:
    """The requester: ``act(obs)`` -> action, ``last_timing`` as :class:`PolicyClient`'s.
    ``wait``: ``"spin"`` polls for the reply (as ``PolicyClient``'s default ``"auto"``
    does), ``"block"`` sleeps in Zenoh's ``recv`` (as ``wait="block"`` does)."""

    def __init__(self, port: int, model: str, session_id: str, first_obs: np.ndarray, prefix: str = "rnrdp",
                 lowlatency: bool = False, wait: str = "spin"):
        """Connects and sends the first act (``first_obs``: the session's laddering) once the
        routes are up."""
        import zenoh

        if wait not in ("spin", "block"):
            raise ValueError(f"wait must be spin or block, got {wait!r}")
        self.block = wait == "block"

        self.session = zenoh.open(_config(f"tcp/127.0.0.1:{port}", False, lowlatency))
        key = f"{prefix}/{model}/session/{session_id}/act"
        deadline = time.monotonic() + 30
        while not any(r.ok for r in self.session.get(key, payload=payload_of(first_obs), timeout=5)):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the minimal lane on port {port} does not answer")
            time.sleep(0.05)
        self.querier = self.session.declare_querier(key, timeout=10, consolidation=zenoh.ConsolidationMode.NONE)
        self.last_timing: dict = {}

    def act(self, obs: np.ndarray) -> np.ndarray:
        t = time.perf_counter()
        replies = self.querier.get(payload=payload_of(obs))
        if self.block:
            r = replies.recv()
        else:
            while (r := replies.try_recv()) is None:
                os.sched_yield()
        reply = msgpack.unpackb(r.ok.payload.to_bytes())
        timing = reply["timing"]
        timing["rtt_ms"] = (time.perf_counter() - t) * 1e3
        self.last_timing = timing
        a = reply["action"]
        return np.frombuffer(a["data"], a["dtype"]).reshape(a["shape"])

    def close(self) -> None:
        self.session.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ckpt")
    ap.add_argument("port", type=int)
    ap.add_argument("--model", default="relocate")
    ap.add_argument("--prefix", default="rnrdp")
    ap.add_argument("--lowlatency", action="store_true")
    args = ap.parse_args(argv)
    serve(args.ckpt, args.port, args.model, args.prefix, args.lowlatency)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
