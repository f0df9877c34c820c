"""Chaos: replicas behind a Zenoh router, sessions acting under load, and at random times a
replica SIGTERMed or killed with SIGKILL and started again; what each kind of event cost.

::

    .venv/bin/python bench/chaos.py                                   # 3 minutes, 2 replicas, 16 sessions at 20 Hz
    .venv/bin/python bench/chaos.py --minutes 1 --sigterm-frac 1      # SIGTERM only: must lose nothing
    .venv/bin/python bench/chaos.py --json runs/chaos.json --plot docs/chaos.png

``--replicas`` replicas of ``--ckpt`` (the shipped ``relocate-rnrdp`` by default), each
with its own ``--replica-id`` and ``--state-dir``, ``--max-batch 1`` by default so that every
forward is the in-process one and a session's actions can be checked for exact equality.
``--sessions`` ``PolicyClient`` loops act at ``--hz`` on their own observation sequences
(standard normal, seeded per session).  After exponential gaps (``--mean-gap-s``) a random
replica gets SIGTERM (share ``--sigterm-frac``) or SIGKILL and is started again with the
same id and state dir; the next gap begins once every replica serves again, so never two
are down at once.

Each failed act, outage (``PolicyClient.outages``), re-ladder (a session created again) and
divergence (a session's actions unequal to an in-process twin's; after a re-creation, the
twin starts again on the observation it was re-created on) is attributed to the event
during which it began: the last one started before it.  Reported per kind of event and
overall: failed acts, seconds lost (sum and longest), re-ladders, divergent sessions, acts
done, median act latency, and the drains' own counts.  SIGKILL may lose sessions; SIGTERM
must not: the verdict line says whether any SIGTERM cost a failed act, a re-ladder, a
divergence or a lost session, and the exit status is 1 if one did.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import collections
import json
import re
import signal
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient, list_models
from rnrdp_server.testing import ServerProcess, ZenohRouter

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("sigterm", "kill9")
TAIL_S = 3.0  # after the last event, the loops go on this long so its recovery is seen
DRAIN_RE = re.compile(r"drained: (\d+) session\(s\) handed off, (\d+) saved, (\d+) lost in ([\d.]+) s")
RESTORED_RE = re.compile(r"restored (\d+) session\(s\) from .* \((\d+) skipped\)")


@dataclass
class Event:
    kind: str
    replica: str
    start: float  # wall clock, time.time(): what PolicyClient.outages records
    down: float = float("nan")  # the old process has exited
    end: float = float("nan")  # every replica serves again
    rc: int | None = None
    drain: dict | None = None  # the drain's own counts (SIGTERM)
    restored: int = 0


@dataclass
class Act:
    index: int  # of the observation in the loop's sequence
    t: float  # finished, wall clock
    rtt_ms: float
    fresh: bool  # the session was (re-)created on this observation and laddered
    action: np.ndarray


@dataclass
class Loop:
    """One session acting at a fixed rate on its own observation sequence until stopped."""

    url: str
    seed: int
    obs_dim: int
    period_s: float
    phase_s: float
    obs: list = field(default_factory=list)
    acts: list = field(default_factory=list)
    errors: list = field(default_factory=list)  # (wall time, observation index, message)
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self):
        self.pc = PolicyClient(self.url, seed=self.seed, zenoh_mode="client", retry_s=60, wait="block")
        self.rng = np.random.default_rng([self.seed, 7])
        self.thread = threading.Thread(target=self.run, name=f"session-{self.seed}", daemon=True)

    def run(self) -> None:
        due = time.monotonic() + self.phase_s
        while not self.stop.wait(max(0.0, due - time.monotonic())):
            o = self.rng.standard_normal(self.obs_dim).astype(np.float32)
            self.obs.append(o)
            i = len(self.obs) - 1
            t0 = time.perf_counter()
            try:
                a = self.pc.act(o)
            except Exception as e:  # noqa: BLE001 - a failed act is what the bench counts
                self.errors.append((time.time(), i, f"{type(e).__name__}: {e}"))
            else:
                lt = self.pc.last_timing
                fresh = bool(lt["recovered"]) or (bool(self.acts) and lt["nfe"] > 1)
                self.acts.append(Act(i, time.time(), (time.perf_counter() - t0) * 1e3, fresh or not self.acts, a))
            # late (an outage): act again at once, then at the rate again; no burst to catch up
            due = max(due + self.period_s, time.monotonic())

    @property
    def reladders(self) -> list[Act]:
        return [a for a in self.acts[1:] if a.fresh]


class Fleet:
    """The replicas: started, replaced and, at exit, ended (only the processes it started)."""

    def __init__(self, ckpt: str, router: ZenohRouter, root: Path, ids: list[str], max_batch: int, drain_timeout_s: float):
        self.ckpt, self.router, self.root, self.ids = ckpt, router, root, ids
        self.max_batch, self.drain_timeout_s = max_batch, drain_timeout_s
        self.servers: dict[str, ServerProcess] = {}
        self.all: list[ServerProcess] = []
        self._lock = threading.Lock()

    def start(self, rid: str) -> ServerProcess:
        srv = ServerProcess(
            ["--ckpt", self.ckpt, "--http", "127.0.0.1:0", "--zenoh", "--zenoh-mode", "client",
             "--zenoh-connect", self.router.endpoint, "--replica-id", rid, "--state-dir", str(self.root / rid),
             "--drain-timeout-s", repr(self.drain_timeout_s), "--precision", "fp32",
             "--max-batch", str(self.max_batch), "--torch-threads", "1"]
        )
        with self._lock:
            self.all.append(srv)
        srv.start()
        self.servers[rid] = srv
        return srv

    def start_all(self) -> None:
        """Every replica, side by side (each start is seconds of loading and warming up)."""
        errors: list[BaseException] = []

        def one(rid: str) -> None:
            try:
                self.start(rid)
            except BaseException as e:  # noqa: BLE001 - raised below, in the caller's thread
                errors.append(e)

        threads = [threading.Thread(target=one, args=(rid,)) for rid in self.ids]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if errors:
            raise errors[0]

    def close(self, keep: Path | None = None) -> None:
        """End every server started (again and again is fine: each is ended once)."""
        with self._lock:
            for n, srv in enumerate(self.all):
                if srv.proc is None or not Path(srv.log_path).exists():  # not started yet, or closed before
                    continue
                srv.kill()  # the state dirs go with the run: nothing to drain to
                if keep is not None:
                    keep.mkdir(parents=True, exist_ok=True)
                    (keep / f"{n:02d}-{srv.replica or 'unstarted'}.log").write_text(srv.log_tail(10**9))
                Path(srv.log_path).unlink(missing_ok=True)


def wait_for_replicas(url: str, want: set[str], timeout_s: float = 60.0) -> None:
    """Until exactly ``want`` replicas answer the model's offers."""
    deadline = time.monotonic() + timeout_s
    while True:
        models = list_models(url, zenoh_mode="client")
        got = set(models[0]["replicas"]) if models else set()
        if got == want:
            return
        if time.monotonic() > deadline:
            raise RuntimeError(f"replicas {sorted(got)} serve after {timeout_s:g} s, expected {sorted(want)}")
        time.sleep(0.2)


def one_event(fleet: Fleet, kind: str, rid: str, url: str) -> Event:
    ev = Event(kind, rid, time.time())
    srv = fleet.servers[rid]
    if kind == "sigterm":
        ev.rc = srv.stop(timeout=fleet.drain_timeout_s + 60)
    else:
        srv.kill()
        ev.rc = srv.proc.returncode
    ev.down = time.time()
    m = DRAIN_RE.search(srv.log_tail(200_000))
    if m:
        ev.drain = {"handed_off": int(m[1]), "saved": int(m[2]), "lost": int(m[3]), "seconds": float(m[4])}
    new = fleet.start(rid)
    m = RESTORED_RE.search(new.log_tail(200_000))
    ev.restored = int(m[1]) if m else 0
    wait_for_replicas(url, set(fleet.ids))
    ev.end = time.time()
    return ev


def busiest(fleet: Fleet, loops: list[Loop], rng: np.random.Generator) -> str:
    """The replica holding the most sessions now (as their clients last heard)."""
    held = collections.Counter(lp.pc.replica_id for lp in loops if lp.pc.replica_id in fleet.ids)
    return held.most_common(1)[0][0] if held else str(rng.choice(fleet.ids))


def chaos(fleet: Fleet, events: list[Event], rng: np.random.Generator, args, url: str, deadline: float,
          stop: threading.Event, failure: list[BaseException], loops: list[Loop]) -> None:
    try:
        while True:
            gap = args.mean_gap_s if args.fixed_gap else float(rng.exponential(args.mean_gap_s))
            if time.monotonic() + gap >= deadline or stop.wait(gap):
                return
            if args.alternate:  # each kind once in turn, on the replica that has sessions to lose
                kind, rid = ("sigterm", "kill9")[len(events) % 2], busiest(fleet, loops, rng)
            else:
                kind = "sigterm" if rng.random() < args.sigterm_frac else "kill9"
                rid = str(rng.choice(fleet.ids))
            events.append(one_event(fleet, kind, rid, url))
    except BaseException as e:  # noqa: BLE001 - handed to the main thread, which stops the run
        failure.append(e)


# -- the figures ----------------------------------------------------------------------------
def window_of(t: float, events: list[Event]) -> int | None:
    """The index of the last event started at or before ``t`` (None: before the first)."""
    k = None
    for i, ev in enumerate(events):
        if ev.start <= t:
            k = i
    return k


def divergence(policy, loop: Loop, exact: bool) -> tuple[float | None, float]:
    """``(time of the first divergent act or None, max |delta|)`` against in-process twins:
    one from the start, and a new one from each observation the session was re-created on."""
    import torch

    worst, first = 0.0, None
    starts = [k for k, a in enumerate(loop.acts) if a.fresh] + [len(loop.acts)]
    with torch.no_grad():
        for k0, k1 in zip(starts, starts[1:]):
            st = policy.new_state(loop.seed)
            for a in loop.acts[k0:k1]:
                want, _ = policy.act(st, torch.as_tensor(loop.obs[a.index][None]))
                d = float(np.abs(want[0].numpy() - a.action).max())
                worst = max(worst, d)
                if first is None and (d > 0 if exact else d > 1e-3):
                    first = a.t
    return first, worst


def summarize(loops: list[Loop], events: list[Event], diverged: dict[int, float | None]) -> dict:
    """Flat figures per kind of event and overall (``_all``)."""
    kind_of = lambda t: None if window_of(t, events) is None else events[window_of(t, events)].kind  # noqa: E731
    out: dict = {}
    for k in (*KINDS, "all"):
        def mine(t, k=k):
            return k == "all" or kind_of(t) == k

        acts = [a for lp in loops for a in lp.acts if mine(a.t)]
        outs = [o for lp in loops for o in lp.pc.outages if mine(o["started_at"])]
        evs = [e for e in events if k == "all" or e.kind == k]
        drains = [e.drain for e in evs if e.drain]
        secs = [float(o["seconds"]) for o in outs]
        out.update({
            f"events_{k}": len(evs),
            f"acts_{k}": len(acts),
            f"failed_acts_{k}": sum(1 for lp in loops for t, _, _ in lp.errors if mine(t)),
            f"outages_{k}": len(outs),
            f"seconds_lost_sum_{k}": round(sum(secs), 3),
            f"seconds_lost_max_{k}": round(max(secs), 3) if secs else 0.0,
            f"reladders_{k}": sum(1 for lp in loops for a in lp.reladders if mine(a.t)),
            f"divergent_{k}": sum(1 for t in diverged.values() if t is not None and mine(t)),
            f"latency_p50_ms_{k}": round(statistics.median(a.rtt_ms for a in acts), 2) if acts else None,
            f"back_s_median_{k}": round(statistics.median(e.end - e.start for e in evs), 2) if evs else None,
            f"handed_off_{k}": sum(d["handed_off"] for d in drains),
            f"saved_{k}": sum(d["saved"] for d in drains),
            f"drain_lost_{k}": sum(d["lost"] for d in drains),
            f"drain_s_max_{k}": max((d["seconds"] for d in drains), default=None),
            f"restored_{k}": sum(e.restored for e in evs),
        })
    out["sigterm_exit_nonzero"] = sum(1 for e in events if e.kind == "sigterm" and e.rc != 0)
    return out


def sigterm_faults(s: dict) -> list[str]:
    """What SIGTERM events cost that they must not (empty: nothing)."""
    names = {"failed_acts": "failed acts", "reladders": "re-ladders", "divergent": "divergent sessions",
             "drain_lost": "sessions lost in drains"}
    bad = [f"{s[f'{k}_sigterm']} {v}" for k, v in names.items() if s[f"{k}_sigterm"]]
    if s["sigterm_exit_nonzero"]:
        bad.append(f"{s['sigterm_exit_nonzero']} non-zero exits")
    return bad


def print_table(s: dict) -> None:
    cols = [("events", "events", "d"), ("acts", "acts", "d"), ("failed", "failed_acts", "d"), ("outages", "outages", "d"),
            ("lost s", "seconds_lost_sum", ".2f"), ("max s", "seconds_lost_max", ".2f"), ("re-ladders", "reladders", "d"),
            ("divergent", "divergent", "d"), ("p50 ms", "latency_p50_ms", ".2f"), ("back s", "back_s_median", ".2f"),
            ("handed/saved/lost", None, "")]
    print(f"{'':>8} " + " ".join(f"{h:>{max(7, len(h))}}" for h, _, _ in cols))
    for k in (*KINDS, "all"):
        cells = []
        for h, key, fmt in cols:
            w = max(7, len(h))
            if key is None:
                v = f"{s[f'handed_off_{k}']}/{s[f'saved_{k}']}/{s[f'drain_lost_{k}']}"
                cells.append(f"{v:>{w}}")
            else:
                v = s[f"{key}_{k}"]
                cells.append(f"{'-':>{w}}" if v is None else f"{v:>{w}{fmt}}")
        print(f"{k:>8} " + " ".join(cells))


def plot(path: Path, loops: list[Loop], events: list[Event], t0: float, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"sigterm": "tab:blue", "kill9": "tab:red"}
    ts = np.array([a.t - t0 for lp in loops for a in lp.acts])
    edges = np.arange(0, max(2.0, np.floor(ts.max()) if ts.size else 2.0), 1.0)  # whole seconds: no partial last bin
    rate, _ = np.histogram(ts, edges)
    fig, (top, bot) = plt.subplots(2, 1, figsize=(8, 4.8), dpi=110, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    top.step(edges[:-1], rate, where="post", color="black", lw=0.8)
    lost, relad = [0.0] * len(events), [0] * len(events)
    for lp in loops:
        for o in lp.pc.outages:
            k = window_of(o["started_at"], events)
            if k is not None:
                lost[k] += float(o["seconds"])
        for a in lp.reladders:
            k = window_of(a.t, events)
            if k is not None:
                relad[k] += 1
    for ev, secs, n in zip(events, lost, relad):
        c = colors[ev.kind]
        top.axvspan(ev.start - t0, ev.end - t0, color=c, alpha=0.2, lw=0)
        bot.bar(ev.start - t0, secs, width=max(0.5, ev.end - ev.start), align="edge", color=c, alpha=0.8)
        if n:
            bot.annotate(f"{n} re-laddered", (ev.start - t0, secs), fontsize=7, xytext=(0, 2), textcoords="offset points")
    for k, c in colors.items():
        top.plot([], [], color=c, alpha=0.4, lw=6, label=f"{'SIGTERM' if k == 'sigterm' else 'SIGKILL'}: signal to serving again")
    top.legend(loc="lower left", fontsize=8)
    top.set_ylabel("acts / s")
    top.set_ylim(bottom=0)
    top.set_title(title, fontsize=10)
    bot.set_ylabel("seconds lost\n(all sessions)")
    bot.set_xlabel("seconds into the run")
    for ax in (top, bot):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# -- the run --------------------------------------------------------------------------------
def _exit_on_sigterm(*_):
    raise SystemExit(143)  # the finally blocks end every process this run started


def run(args) -> tuple[dict, list[Loop], list[Event], float]:
    import torch
    from tqdm import tqdm

    from rnrdp.checkpoint import load_policy

    torch.set_num_threads(1)  # the twins: one thread, as the servers' forwards
    policy = load_policy(args.ckpt)
    obs_dim = int(policy.cfg.obs_dim)
    rng = np.random.default_rng(args.seed)
    ids = [f"chaos{i}" for i in range(args.replicas)]
    events: list[Event] = []
    loops: list[Loop] = []
    failure: list[BaseException] = []
    stop = threading.Event()
    chaos_thread = None
    interrupted = False
    with ZenohRouter() as router, tempfile.TemporaryDirectory(prefix="rnrdp-chaos-") as tmp:
        url = f"zenoh:{router.endpoint}"
        fleet = Fleet(args.ckpt, router, Path(tmp), ids, args.max_batch, args.drain_timeout_s)
        try:
            fleet.start_all()
            wait_for_replicas(url, set(ids))
            loops = [Loop(url, args.seed * 1000 + i, obs_dim, 1.0 / args.hz, i / (args.hz * args.sessions))
                     for i in range(args.sessions)]
            for lp in loops:
                lp.thread.start()
            ladder_by = time.monotonic() + 120
            while not all(lp.acts or lp.errors for lp in loops):  # every session laddered
                if time.monotonic() > ladder_by:
                    raise RuntimeError("the sessions did not get their first actions within 120 s")
                time.sleep(0.05)
            t0 = time.time()
            deadline = time.monotonic() + 60 * args.minutes
            chaos_thread = threading.Thread(target=chaos, args=(fleet, events, rng, args, url, deadline, stop, failure, loops),
                                            daemon=True)
            chaos_thread.start()
            bar = tqdm(total=round(60 * args.minutes), unit="s", desc="chaos", disable=args.no_progress, file=sys.stderr)
            while (chaos_thread.is_alive() or time.monotonic() < deadline) and not failure:
                time.sleep(0.5)
                bar.n = min(bar.total, round(time.time() - t0))
                bar.set_postfix(acts=sum(len(lp.acts) for lp in loops), events=len(events),
                                failed=sum(len(lp.errors) for lp in loops), refresh=False)
                bar.refresh()
            bar.close()
            if failure:
                raise failure[0]
            time.sleep(TAIL_S)
        except BaseException:
            interrupted = True
            raise
        finally:
            stop.set()
            for lp in loops:
                lp.stop.set()
            keep = Path(args.logs) if args.logs else None
            if chaos_thread is not None:  # an event in progress ends with its replica started again
                chaos_thread.join(10 if interrupted else fleet.drain_timeout_s + 150)
            # The loops end their act in flight while every replica still serves: closing the
            # fleet under it would make it retry against nothing for retry_s and count a
            # failure that no event caused.
            for lp in loops:
                lp.thread.join(1 if interrupted else 70)  # an act rides out at most retry_s = 60 s
            fleet.close(keep)
            if chaos_thread is not None and chaos_thread.is_alive():
                chaos_thread.join(150)  # a replica it was starting: ended once started
                fleet.close(keep)
            for lp in loops:
                if not lp.thread.is_alive():  # one still in an act holds its client's lock: left to the exit
                    lp.pc.close()
    exact = args.max_batch == 1
    diverged: dict[int, float | None] = {}
    worst = 0.0
    for lp in tqdm(loops, desc="twins", unit="session", disable=args.no_progress, file=sys.stderr):
        diverged[lp.seed], d = divergence(policy, lp, exact)
        worst = max(worst, d)
    s = summarize(loops, events, diverged)
    s["max_abs_delta"] = worst
    s["duration_s"] = round(max((a.t for lp in loops for a in lp.acts), default=t0) - t0, 1)
    s["acts_per_s"] = round(s["acts_all"] / s["duration_s"], 1) if s["duration_s"] else 0.0
    return s, loops, events, t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=3.0)
    p.add_argument("--replicas", type=int, default=2)
    p.add_argument("--sessions", type=int, default=16)
    p.add_argument("--hz", type=float, default=20.0, help="each session's control rate")
    p.add_argument("--ckpt", default=str(ROOT / "checkpoints" / "relocate-rnrdp"))
    p.add_argument("--max-batch", type=int, default=1, help="1: actions checked for exact equality (else within 1e-3)")
    p.add_argument("--mean-gap-s", type=float, default=8.0, help="mean seconds between events (exponential)")
    p.add_argument("--fixed-gap", action="store_true", help="every gap is --mean-gap-s (short reproducible runs)")
    p.add_argument("--sigterm-frac", type=float, default=0.5, help="share of events that are SIGTERM (the rest SIGKILL)")
    p.add_argument("--alternate", action="store_true",
                   help="SIGTERM, SIGKILL, SIGTERM, ..., each on the replica holding the most sessions (overrides --sigterm-frac)")
    p.add_argument("--drain-timeout-s", type=float, default=10.0, help="the replicas' --drain-timeout-s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, metavar="PATH", help="also write the figures here (flat keys)")
    p.add_argument("--plot", default=None, metavar="PATH", help="a PNG: acts/s over time with the events, seconds lost per event")
    p.add_argument("--logs", default=None, metavar="DIR", help="keep every server's log here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    for name in ("minutes", "hz", "mean_gap_s", "drain_timeout_s"):
        if not getattr(args, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)!r}")
    for name in ("replicas", "sessions", "max_batch"):
        if getattr(args, name) < (2 if name == "replicas" else 1):
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)} is too small (replicas >= 2, sessions and max-batch >= 1)")
    if not 0 <= args.sigterm_frac <= 1:
        p.error(f"--sigterm-frac must be within [0, 1], got {args.sigterm_frac!r}")
    if not Path(args.ckpt).exists():
        p.error(f"--ckpt {args.ckpt}: no such checkpoint file or folder")
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    print(f"chaos: {args.minutes:g} min, {args.replicas} replicas, {args.sessions} sessions at {args.hz:g} Hz, "
          f"--max-batch {args.max_batch}, mean gap {args.mean_gap_s:g} s, SIGTERM share {args.sigterm_frac:g}, "
          f"{Path(args.ckpt).name}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}", flush=True)
    try:
        s, loops, events, t0 = run(args)
    except RuntimeError as e:
        print(f"chaos: {e}", file=sys.stderr)
        return 2
    for ev in events:
        d = ev.drain or {}
        print(f"  {ev.start - t0:6.1f} s  {ev.kind:>7} {ev.replica}: exit {ev.rc}, serving again after {ev.end - ev.start:.2f} s"
              + (f", drain {d['seconds']:.2f} s: {d['handed_off']} handed off, {d['saved']} saved, {d['lost']} lost" if d else "")
              + f", {ev.restored} restored")
    print_table(s)
    msgs = collections.Counter(re.sub(r"[0-9a-f]{32}", "<hex>", m) for lp in loops for _, _, m in lp.errors)
    for m, n in msgs.most_common(3):
        print(f"  {n} failed act(s): {m[:300]}")
    print(f"{s['acts_all']} acts in {s['duration_s']:g} s ({s['acts_per_s']:g}/s); max |action - twin| {s['max_abs_delta']:.3g}")
    bad = sigterm_faults(s)
    s["verdict_ok"] = not bad
    if bad:
        print(f"verdict: FAIL: {s['events_sigterm']} SIGTERM event(s) cost {', '.join(bad)}")
    else:
        print(f"verdict: ok: {s['events_sigterm']} SIGTERM event(s) cost 0 failed acts, 0 re-ladders, 0 divergent sessions; "
              f"{s['events_kill9']} SIGKILL event(s) cost {s['failed_acts_kill9']} failed acts, {s['reladders_kill9']} re-ladders, "
              f"{s['seconds_lost_sum_kill9']:.1f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        settings = {k: v for k, v in vars(args).items() if k not in ("json", "plot", "no_progress")}
        Path(args.json).write_text(json.dumps({**settings, "cores": os.cpu_count(), **s}, indent=1))
    if args.plot:
        plot(Path(args.plot), loops, events, t0, f"chaos: {args.replicas} replicas, {args.sessions} sessions at {args.hz:g} Hz, "
             f"{Path(args.ckpt).name}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
