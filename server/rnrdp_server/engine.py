"""Sessions and cross-session batching, independent of any transport.

Every served model has a :class:`ModelRunner` with one worker thread.  A session holds
one ``B = 1`` policy state (relay buffer or chunk queue, observation window, noise
counter, step count).  Requests are :class:`Job` objects queued on the session's
model; each worker iteration

1. admits the queued jobs (at most one per session: a session with a job in flight
   refuses a second one with 409), pushing each job's observation into its session;
2. picks up to ``max_batch`` sessions that need a network evaluation -- one-NFE acts
   first, then laddering / DDPM sessions, oldest first -- stacks their states, runs
   exactly one ``policy.forward`` (on CPU cut into up to ``shards`` parallel
   single-threaded shards of at least ``min_shard`` sessions) and splits the result back;
3. answers every job whose session no longer needs a forward (its action is popped)
   right away; laddering sessions stay in flight for the next iterations.

When the worker is idle and a job arrives it may wait for the other recently active
sessions of the model to send theirs, so closed-loop clients are batched together: up to
``max_wait_ms``, or ``max_wait_frac`` of the last forward's time when that is longer (a
wait is worth more when the forward it fills is long).  A lone session never waits.

A transport may offer a job for *inline* execution (Zenoh does): when the model is idle,
no other session is expected back within the wait, and the act needs at most one
forward, the submitting thread runs it itself.  That saves two thread hand-offs
(submit -> worker -> reply) on the latency-critical single-session path; the thread is
held for at most one forward.  Everything else goes through the worker, which counts as
idle from the moment it answers its last open job.

A session's actions depend only on its seed and observations (counter-based noise), so
neither batching nor the inline path changes results.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from rnrdp_client.protocol import valid_id, valid_name
from rnrdp_client.replicas import pinned_session_id, replica_of
from rnrdp_server.config import ServeConfig
from rnrdp_server.errors import ApiError
from rnrdp_server.metrics import Metrics
from rnrdp_server.replica import default_replica_id
from rnrdp_server.validate import ImageSpec, check_obs, check_visual_obs, parse_act, parse_create, parse_reset

log = logging.getLogger("rnrdp_server")

Done = Callable[[int, dict], None]  # (HTTP status, reply body), called exactly once


@dataclass
class ServedModel:
    """A policy under a served name (several names may share one network)."""

    name: str
    policy: Any  # rnrdp.policy.Policy
    checkpoint: str | None = None
    init: str | None = None
    precision: Any = None  # rnrdp.precision.PrecisionInfo (None: fp32, never checked)

    def metadata(self) -> dict:
        m = dict(self.policy.metadata())
        p = self.policy
        m["name"] = self.name
        m.setdefault("sampler", None)
        m.setdefault("num_inference_steps", None)
        if m["kind"] == "rnrdp":
            m["init"] = getattr(p, "init", None)
            m["first_act_nfe"] = p.cfg.buffer_size if m["init"] == "ladder" else 1
        else:
            m["first_act_nfe"] = int(m["num_inference_steps"])
        m["obs_keys"] = list(m["obs_spec"])
        m["device"] = str(p.device)
        m["compiled"] = p.compiled
        m.update(_precision_fields(self.precision))
        m["cuda_graphs"] = getattr(p, "graphs", None) is not None
        m["checkpoint"] = self.checkpoint
        return m


def _precision_fields(info) -> dict:
    """``/models``' precision fields (``--precision``, :mod:`rnrdp.precision`)."""
    if info is None:
        return {"precision": "fp32", "bf16_from_batch": None}
    d = info.as_dict()
    return {"precision": d.pop("precision"), "bf16_from_batch": d.pop("bf16_from_batch"), "precision_detail": d}


def table_key(sid: str, owner: str | None) -> str:
    """The session table's key: ids are per owner, so two API keys may each hold a session
    ``robot1`` and neither can reach, or learn of, the other's (ids and key names cannot
    hold ``/``)."""
    return sid if owner is None else f"{owner}/{sid}"


class Session:
    __slots__ = (
        "id",
        "owner",
        "key",
        "runner",
        "seed",
        "state",
        "busy",
        "created_at",
        "last_used",
        "step",
        "nfe_total",
        "t_done",
        "think",
        "next_forwards",
    )

    def __init__(self, sid: str, runner: "ModelRunner", seed: int, owner: str | None = None):
        self.id = sid
        self.owner = owner  # the API key name that created it (None: open server)
        self.key = table_key(sid, owner)
        self.runner = runner
        self.seed = seed
        self.state = None  # created lazily by the worker (torch work stays off the transports)
        self.busy = False
        self.created_at = time.time()
        self.last_used = time.monotonic()
        self.step = 0  # actions returned since creation / reset
        self.nfe_total = 0
        self.t_done: float | None = None  # perf_counter of the last reply (batching heuristic)
        self.think: float | None = None  # EMA of reply -> next request
        self.next_forwards: int | None = None  # forwards the next act needs, when known (inline path)

    def summary(self) -> dict:
        st, pol = self.state, self.runner.model.policy
        phase, extra = "fresh", {}
        if st is not None and bool(st.has_obs[0]):
            if hasattr(st, "warmup"):
                w = int(st.warmup[0])
                phase = "laddering" if w > 0 and not bool(st.has_head[0]) else "relaying"
                extra["warmup_left"] = w
            else:
                extra["queue_left"] = int(st.queue_left[0])
                extra["denoise_step"] = int(st.k[0])
                phase = "chunk"
        return {
            "session_id": self.id,
            "model": self.runner.name,
            "seed": self.seed,
            "step": self.step,
            "nfe_total": self.nfe_total,
            "phase": phase,
            "busy": self.busy,
            "created_at": self.created_at,
            "idle_s": round(time.monotonic() - self.last_used, 6),
            "state_bytes": int(st.nbytes()) if st is not None else 0,
            "obs_horizon": pol.cfg.obs_horizon,
            "replica_id": self.runner.cfg.replica_id,
            **extra,
        }


@dataclass(eq=False)
class Job:
    kind: str  # "act" | "prime"
    session: Session
    obs: "np.ndarray | dict[str, np.ndarray]"  # (C_o,) float32, or check_visual_obs's map
    done: Done
    fresh: bool = False  # replace the session's state by a fresh one first (reset)
    t_submit: float = field(default_factory=time.perf_counter)
    t_start: float | None = None
    nfe: int = 0
    remaining: int = 1  # estimated forwards left (scheduling only)
    batch: int = 0  # largest forward this job rode in
    seq: int = 0
    by_worker: bool = False  # taken by the worker (counted in ModelRunner._open)


STARVE_S = 0.5


def _obs_batch(obs: list):
    """The observations of ``len(obs)`` jobs as one batch for ``policy.observe``: ``(B, C_o)``,
    or a visual policy's map of ``(B, ...)`` tensors."""
    if isinstance(obs[0], dict):
        return {k: torch.from_numpy(np.stack([o[k] for o in obs]) if len(obs) > 1 else obs[0][k][None]) for k in obs[0]}
    return torch.from_numpy(np.stack(obs) if len(obs) > 1 else obs[0][None])


def _stack(states: list):
    return type(states[0]).stack(states) if len(states) > 1 else states[0]


def _forward_in_inference_mode(policy, state) -> None:
    with torch.inference_mode():  # thread-local: each shard thread enters it
        policy.forward(state)


def _status(policy, state) -> tuple[list[bool], list[bool], list[int]]:
    """Per row, with as few tensor ops as possible: needs a forward; still laddering
    (RNR-DP warm-up, whose heads are discarded); estimated forwards left before an action."""
    nf = policy.needs_forward(state).tolist()
    w = getattr(state, "warmup", None)
    if w is not None:  # RNR-DP: needs_forward == ~has_head
        wl = w.tolist()
        return nf, [x > 0 and f for x, f in zip(wl, nf)], [x + 1 for x in wl]
    k = getattr(state, "k", None)
    if k is not None:  # DP: denoising steps done on the current chunk
        n = int(getattr(policy, "num_inference_steps", 1))
        return nf, [False] * len(nf), [max(1, n - x) for x in k.tolist()]
    return nf, [False] * len(nf), [1] * len(nf)


class ModelRunner:
    """One served model: its worker thread, its queue, its batching."""

    def __init__(self, model: ServedModel, cfg: ServeConfig, metrics: Metrics):
        self.model = model
        self.name = model.name
        self.policy = model.policy
        self.cfg = cfg
        self.metrics = metrics
        self.obs_dim = int(model.policy.cfg.obs_dim)
        pc = model.policy.cfg
        self.images: ImageSpec = {
            k: (tuple(shp), np.dtype(np.uint16 if k.endswith("_depth") else np.uint8))
            for k, shp in zip(pc.image_keys, pc.image_shapes)
        }
        self._meta = model.metadata()
        self._meta["replica_id"] = cfg.replica_id
        self._cond = threading.Condition(threading.Lock())
        self._pending: collections.deque[Job] = collections.deque()
        self._recent: dict[str, Session] = {}  # sessions answered lately and not back yet
        self._busy = False  # the worker holds jobs (waiting for a batch or computing)
        self._open = 0  # jobs the worker took and has not answered yet
        self._inline = False  # a transport thread is running a job inline
        self._fwd_s = 0.0  # wall time of the latest forward
        on_cpu = torch.device(model.policy.device).type == "cpu"
        self._shards = max(1, cfg.shards) if on_cpu else 1
        self._pool = (
            ThreadPoolExecutor(self._shards - 1, thread_name_prefix=f"rnrdp-shard-{self.name}") if self._shards > 1 else None
        )
        self._stopping = False
        self._seq = 0
        self._delay = cfg.debug_forward_delay_ms / 1000.0
        self._thread = threading.Thread(target=self._run, name=f"rnrdp-worker-{self.name}", daemon=True)
        self._m_batch = metrics.child(metrics.batch, self.name)
        self._m_forward = metrics.child(metrics.forward, self.name)
        self._m_queue = metrics.child(metrics.queue, self.name)
        self._m_compute = metrics.child(metrics.compute, self.name)
        self._m_nfe = metrics.child(metrics.nfe, self.name)
        self._m_inline = metrics.child(metrics.inline, self.name)
        self.forwards = 0

    @property
    def metadata(self) -> dict:
        return self._meta

    def start(self, warmup: bool = True) -> None:
        self._warm = threading.Event()
        self._do_warmup = warmup
        self._thread.start()

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self._warm.wait(timeout)

    def _groups(self, jobs: list[Job]) -> list[list[Job]]:
        """``jobs`` cut into contiguous shards of at least ``min_shard`` sessions, one per
        shard thread."""
        k = min(self._shards, len(jobs) // max(1, self.cfg.min_shard)) if self._pool is not None else 1
        if k <= 1:
            return [jobs]
        q, r = divmod(len(jobs), k)
        out, i = [], 0
        for g in range(k):
            n = q + (g < r)
            out.append(jobs[i : i + n])
            i += n
        return out

    def _forward_shards(self, states: list) -> None:
        """``policy.forward`` on every stacked state; shards after the first run on the
        pool's threads at the same time.

        Why shards and not intra-op threads: a forward is a few hundred small ops, and an
        OpenMP team either sleeps between them (a wake-up per op: batched forwards 1.6x
        slower on this VM) or spins (several times slower as soon as another process wants
        the core).  Independent single-threaded forwards need neither."""
        pol = self.policy
        futures = [self._pool.submit(_forward_in_inference_mode, pol, st) for st in states[1:]] if len(states) > 1 else []
        try:
            pol.forward(states[0])
        finally:
            errors = [f.exception() for f in futures]
        for e in errors:
            if e is not None:
                raise e

    def _warmup(self) -> None:
        """Throwaway forwards: the first calls into torch are slow (allocator, kernels),
        on every shard thread."""
        try:
            pol = self.policy
            st = pol.new_state(0)
            pol.observe(st, pol.zero_obs(1))
            pol.forward(st)
            n = self._shards if self._pool is not None else 1
            sts = [pol.new_state(list(range(self.cfg.min_shard))) for _ in range(n)]
            for x in sts:
                pol.observe(x, pol.zero_obs(self.cfg.min_shard))
            self._forward_shards(sts)
        except Exception:  # noqa: BLE001 - a broken model reports on its first request
            log.exception("warm-up forward failed on model %s", self.name)

    def stop(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def submit(self, job: Job, inline: bool = False) -> None:
        """Queue ``job`` for the worker, or with ``inline`` run it on this thread when the
        model is idle and nobody else is expected (see the module docstring)."""
        s = job.session
        if s.t_done is not None:  # think time of this closed loop: reply -> next request
            sample = min(job.t_submit - s.t_done, 1.0)
            s.think = sample if s.think is None else 0.7 * s.think + 0.3 * sample
        with self._cond:
            if self._stopping:
                raise ApiError("shutting_down", "the server is stopping")
            self._recent.pop(s.key, None)
            self._seq += 1
            job.seq = self._seq
            now = time.perf_counter()
            here: int | None = None
            if inline and self.cfg.inline and not (self._busy or self._inline or self._pending):
                here = self._inline_forwards(job)
                if here is not None and self._coming_soon(now, now + self._wait_s()):
                    here = None
            if here is not None:
                self._inline = True
            else:
                self._pending.append(job)
                self._cond.notify()
        if here is not None:
            self._run_inline(job, here)

    def _inline_forwards(self, job: Job) -> int | None:
        """The forwards (0 or 1) an act needs if it may run inline, else ``None``."""
        s = job.session
        if job.kind != "act" or job.fresh or s.state is None:
            return None
        n = s.next_forwards
        if n is None:
            n = self._forwards_before_action(s.state)
        return n if n <= 1 else None

    def _forwards_before_action(self, state) -> int:
        nf, _, left = _status(self.policy, state)
        return left[0] if nf[0] else 0

    def _run_inline(self, job: Job, forwards: int) -> None:
        """The single-session path, straight through: observe, at most one forward, reply.
        ``forwards`` comes from the session's status, so after it the action is ready (if
        not, ``pop_action`` refuses and the act fails cleanly)."""
        pol = self.policy
        try:
            with torch.inference_mode():
                st = job.session.state
                try:
                    pol.observe(st, _obs_batch([job.obs]))
                    t0 = job.t_start = time.perf_counter()
                    if forwards:
                        pol.forward(st)
                        if self._delay:
                            time.sleep(self._delay)
                        self._fwd_s = time.perf_counter() - t0
                        job.nfe, job.batch = 1, 1
                except Exception as e:  # noqa: BLE001 - keep serving everyone else
                    log.exception("inline act failed on model %s", self.name)
                    job.session.state = None
                    self._finish_error(job, ApiError("internal_error", f"forward failed: {type(e).__name__}: {e}"))
                    return
                self._finish_act([job], st)
                s = job.session
                if s.state is st:  # off the critical path: what the session's next act will need
                    s.next_forwards = self._forwards_before_action(st)
                if forwards:
                    self._count_forward(1, self._fwd_s)
        finally:
            self._m_inline.inc()
            with self._cond:
                self._inline = False
                if self._pending:
                    self._cond.notify()

    def _wait_s(self) -> float:
        return max(self.cfg.max_wait_ms / 1000.0, self.cfg.max_wait_frac * self._fwd_s)

    # -- worker ---------------------------------------------------------------------------
    def _coming_soon(self, now: float, deadline: float) -> bool:
        """Whether a recently answered session is predicted back before ``deadline``.

        Each session's "think time" (reply sent -> its next request) is tracked; a
        closed-loop client is expected at ``t_done + think``.  One already overdue by more
        than a wait is not worth waiting for (sessions driven one after another by a single
        process are late and early by turns), and one overdue by more than its usual think
        time (plus the wait) counts as idle and is forgotten, so a lone session or one that
        went quiet never makes the others wait."""
        slack = self._wait_s()
        soon, stale = False, []
        for sid, s in self._recent.items():
            think = s.think if s.think is not None else slack
            if now - s.t_done > 2 * think + slack:
                stale.append(sid)
            elif now - slack <= s.t_done + think <= deadline:
                soon = True
        for sid in stale:
            del self._recent[sid]
        return soon

    def _take(self, have_inflight: bool) -> list[Job] | None:
        """Block for work; ``None`` means stop."""
        cfg = self.cfg
        with self._cond:
            if not have_inflight:
                self._busy = False
                while (self._inline or not self._pending) and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return None
                self._busy = True
                wait = self._wait_s()
                if wait > 0 and self._pending:
                    # the idle worker waits at most `wait`, and only for sessions predicted back by then
                    deadline = max(self._pending[0].t_submit, time.perf_counter()) + wait
                    while not self._stopping and len(self._pending) < cfg.max_batch:
                        now = time.perf_counter()
                        if now >= deadline or not self._coming_soon(now, deadline):
                            break
                        self._cond.wait(deadline - now)
            elif self._stopping:
                return None
            cap = 4 * cfg.max_batch
            new = []
            while self._pending and len(new) < cap:
                new.append(self._pending.popleft())
            for j in new:
                j.by_worker = True
            self._open += len(new)
            return new

    def _run(self) -> None:
        with torch.inference_mode():
            if self._do_warmup:
                self._warmup()
            self._warm.set()
            inflight: list[Job] = []
            while True:
                new = self._take(bool(inflight))
                if new is None:
                    break
                if new:
                    inflight.extend(self._admit(new))
                if inflight:
                    inflight = self._step(inflight)
            for j in inflight:
                self._finish_error(j, ApiError("shutting_down", "the server stopped before this request finished"))
            with self._cond:
                rest, self._pending = list(self._pending), collections.deque()
            for j in rest:
                self._finish_error(j, ApiError("shutting_down", "the server stopped before this request finished"))

    def _admit(self, jobs: list[Job]) -> list[Job]:
        """Push each job's observation; answer the ones that need no forward."""
        pol = self.policy
        need: list[Job] = []
        try:
            for j in jobs:
                s = j.session
                if s.state is None or j.fresh:
                    s.state = pol.new_state(s.seed)
            batch = _stack([j.session.state for j in jobs])
            pol.observe(batch, _obs_batch([j.obs for j in jobs]))
            nf, warm, left = _status(pol, batch)
            parts = batch.split() if len(jobs) > 1 else [batch]
        except Exception as e:  # noqa: BLE001 - keep serving everyone else
            log.exception("observe failed on model %s", self.name)
            for j in jobs:
                j.session.state = None
                self._finish_error(j, ApiError("internal_error", f"observe failed: {type(e).__name__}: {e}"))
            return []
        now = time.perf_counter()
        for j, part, f, w, r in zip(jobs, parts, nf, warm, left):
            j.session.state = part
            if (j.kind == "act" and f) or (j.kind == "prime" and w):
                j.remaining = r - 1 if j.kind == "prime" else r
                need.append(j)
            else:
                j.t_start = now
                if j.kind == "act":
                    self._finish_act([j], part)
                else:
                    self._finish_prime(j)
        return need

    def _step(self, inflight: list[Job]) -> list[Job]:
        """One forward over up to ``max_batch`` sessions; returns the jobs still in flight."""
        if len(inflight) > self.cfg.max_batch:
            # one-NFE acts first (they answer a control loop now), then the rest oldest first;
            # a job waiting longer than STARVE_S is served regardless, so laddering never starves
            now = time.perf_counter()
            inflight.sort(key=lambda j: (j.remaining > 1 and now - j.t_submit < STARVE_S, j.seq))
            todo, wait = inflight[: self.cfg.max_batch], inflight[self.cfg.max_batch :]
        else:
            todo, wait = inflight, []
        n = len(todo)
        t0 = time.perf_counter()
        for j in todo:
            if j.t_start is None:
                j.t_start = t0
        try:
            groups = self._groups(todo)
            batches = [_stack([j.session.state for j in g]) for g in groups]
            self._forward_shards(batches)
            if self._delay:
                time.sleep(self._delay)
            t1 = time.perf_counter()
            self._fwd_s = t1 - t0
        except Exception as e:  # noqa: BLE001
            log.exception("forward failed on model %s (batch %d)", self.name, n)
            for j in todo:
                j.session.state = None  # possibly half-updated: the session starts over
                self._finish_error(j, ApiError("internal_error", f"forward failed: {type(e).__name__}: {e}"))
            return wait
        still = []
        for g, batch in zip(groups, batches):
            still += self._after_forward(g, batch, n)
        self._count_forward(n, t1 - t0)  # after the replies: bookkeeping is off the critical path
        return still + wait

    def _count_forward(self, n: int, seconds: float) -> None:
        self.forwards += 1
        self._m_batch.observe(n)
        self._m_forward.observe(seconds)
        self._m_nfe.inc(n)

    def _after_forward(self, todo: list[Job], batch, n: int) -> list[Job]:
        """Answer the jobs of one shard whose forward is done; returns those still in flight."""
        try:
            nf, warm, _ = _status(self.policy, batch)
        except Exception as e:  # noqa: BLE001
            log.exception("status failed on model %s", self.name)
            for j in todo:
                j.session.state = None
                self._finish_error(j, ApiError("internal_error", f"forward failed: {type(e).__name__}: {e}"))
            return []
        done_flags = [(not f) if j.kind == "act" else (not w) for j, f, w in zip(todo, nf, warm)]
        for j in todo:
            j.nfe += 1
            j.remaining = max(1, j.remaining - 1)
            if n > j.batch:
                j.batch = n
        still = [j for j, d in zip(todo, done_flags) if not d]
        if len(todo) > 1 and all(done_flags) and all(j.kind == "act" for j in todo):
            # the steady state: every session relays once and gets its action -- pop batched
            self._finish_act(todo, batch)
            return []
        parts = batch.split() if len(todo) > 1 else [batch]
        acts = []
        for j, part, d in zip(todo, parts, done_flags):
            j.session.state = part
            if d:
                if j.kind == "act":
                    acts.append((j, part))
                else:
                    self._finish_prime(j)
        for j, part in acts:
            self._finish_act([j], part)
        return still

    # -- completions ----------------------------------------------------------------------
    def _release(self, j: Job, now_mono: float) -> None:
        s = j.session
        s.nfe_total += j.nfe
        s.last_used = now_mono
        s.t_done = time.perf_counter()
        s.next_forwards = None  # unknown until the inline path works it out
        with self._cond:  # an inline run and the worker both get here
            self._recent[s.key] = s
            self._done_by_worker(j)
        s.busy = False  # before replying: the client may send its next act at once

    def _finish_act(self, jobs: list[Job], state) -> None:
        """Pop the action of every job's session; ``state`` stacks them in order.  The
        sessions get their states back before any is released (a reset or GET may come
        in as soon as one is); the metrics wait until the replies are out."""
        try:
            a = self.policy.pop_action(state)
            if a.device.type != "cpu" or a.dtype != torch.float32:
                a = a.to("cpu", torch.float32)
            actions = a.numpy()  # a fresh tensor: its rows go out as they are, uncopied
        except Exception as e:  # noqa: BLE001
            log.exception("pop_action failed on model %s", self.name)
            for j in jobs:
                j.session.state = None
                self._finish_error(j, ApiError("internal_error", f"pop_action failed: {type(e).__name__}: {e}"))
            return
        t = time.perf_counter()
        now_mono = time.monotonic()
        rid = self.cfg.replica_id
        replies = []
        for i, j in enumerate(jobs):
            s = j.session
            step = s.step
            s.step += 1
            q, c = j.t_start - j.t_submit, t - j.t_start
            body = {
                "session_id": s.id,
                "model": self.name,
                "replica_id": rid,
                "action": actions[i],
                "step": step,
                "nfe": j.nfe,
                "timing": {"queue_ms": q * 1e3, "compute_ms": c * 1e3, "batch": j.batch},
            }
            replies.append((j, body))
        if len(jobs) > 1:
            for j, part in zip(jobs, state.split()):
                j.session.state = part
        for j, body in replies:
            self._release(j, now_mono)
            self._reply(j, 200, body)
        for j, body in replies:
            self._m_queue.observe(body["timing"]["queue_ms"] / 1e3)
            self._m_compute.observe(body["timing"]["compute_ms"] / 1e3)

    def _finish_prime(self, j: Job) -> None:
        t = time.perf_counter()
        s = j.session
        self._release(j, time.monotonic())
        body = s.summary()
        body.update(nfe=j.nfe, timing={"queue_ms": (j.t_start - j.t_submit) * 1e3, "compute_ms": (t - j.t_start) * 1e3, "batch": j.batch})
        self._reply(j, 200, body)

    def _done_by_worker(self, j: Job) -> None:
        """Caller holds the lock.  When the worker answers its last open job it counts as
        idle at once, before the reply goes out: a lone session's next act may then run
        inline even if it arrives before the worker is back in ``_take`` (under load it
        otherwise would not, and every later act would queue behind the worker too)."""
        if j.by_worker:
            j.by_worker = False
            self._open -= 1
            if self._open == 0 and not self._pending:
                self._busy = False

    def _finish_error(self, j: Job, err: ApiError) -> None:
        with self._cond:
            self._done_by_worker(j)
        s = j.session
        s.last_used = time.monotonic()
        s.busy = False
        self._reply(j, err.status, err.body())

    def _reply(self, j: Job, status: int, body: dict) -> None:
        try:
            j.done(status, body)
        except Exception:  # noqa: BLE001 - a broken transport callback must not kill the worker
            log.exception("reply callback failed")


class Engine:
    """All served models and the session table; the transport-neutral API.

    Methods that may need the model (``act``, ``create``, ``reset`` with an obs) take a
    ``done(status, body)`` callback that is called exactly once, possibly from a worker
    thread; the others return the reply body.  Refusals raise :class:`ApiError` at once
    and change no state.
    """

    def __init__(self, models: list[ServedModel], cfg: ServeConfig | None = None, metrics: Metrics | None = None):
        if not models:
            raise ValueError("at least one model must be served")
        cfg = cfg or ServeConfig()
        if not cfg.replica_id:
            cfg = dataclasses.replace(cfg, replica_id=default_replica_id())
        self.cfg = cfg
        self.replica_id = cfg.replica_id
        self.metrics = metrics or Metrics()
        self.runners: dict[str, ModelRunner] = {}
        for m in models:
            if m.name in self.runners:
                raise ValueError(f"two models are named {m.name!r}")
            if not valid_name(m.name):
                raise ValueError(f"model name {m.name!r} must match [A-Za-z0-9_.-]{{1,64}}")
            self.runners[m.name] = ModelRunner(m, self.cfg, self.metrics)
        self.default_model = next(iter(self.runners)) if len(self.runners) == 1 else None
        self.instance = uuid.uuid4().hex[:12]
        self.started_at = time.time()
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}  # by table_key(id, owner)
        self._tombstones: collections.OrderedDict[str, tuple[str, float]] = collections.OrderedDict()
        self._owned: collections.Counter[str | None] = collections.Counter()  # sessions per owner
        self._janitor_stop = threading.Event()
        self._janitor = threading.Thread(target=self._janitor_loop, name="rnrdp-janitor", daemon=True)
        self._g_sessions = {n: self.metrics.child(self.metrics.sessions, n) for n in self.runners}
        self._c_evicted = {n: self.metrics.child(self.metrics.evicted, n) for n in self.runners}
        self._running = False
        self._churn = 0  # sessions created + dropped (for the allocator trim)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self, warmup: bool = True, timeout: float = 120.0) -> None:
        for r in self.runners.values():
            r.start(warmup)
        for r in self.runners.values():
            r.wait_ready(timeout)
        self._janitor.start()
        self._running = True

    def stop(self) -> None:
        self._running = False
        self._janitor_stop.set()
        for r in self.runners.values():
            r.stop()

    # -- helpers --------------------------------------------------------------------------
    def _runner(self, model: Any) -> ModelRunner:
        if model is None:
            if self.default_model is None:
                raise ApiError(
                    "model_required", f"this server serves several models ({', '.join(self.runners)}): name one with 'model'"
                )
            return self.runners[self.default_model]
        if not isinstance(model, str):
            raise ApiError("invalid_request", f"'model' must be a string, got {type(model).__name__}")
        r = self.runners.get(model)
        if r is None:
            raise ApiError("unknown_model", f"unknown model {model!r}; served: {', '.join(self.runners)}")
        return r

    def _lookup(self, sid: str, owner: str | None) -> Session:
        """Caller holds the lock.  Another owner's session is looked up under another key:
        it is unknown here, exactly like an id never created."""
        key = table_key(sid, owner)
        s = self._sessions.get(key)
        if s is not None:
            return s
        if key in self._tombstones:
            model, t = self._tombstones[key]
            raise ApiError(
                "session_evicted",
                f"session {sid!r} (model {model}) was evicted after being idle more than {self.cfg.session_ttl_s:g} s; "
                "create it again",
            )
        home = replica_of(sid)  # (not the API key owner: the replica the id names)
        where = ""
        if home not in (None, self.replica_id):  # a proxy sent it to the wrong replica (deploy/README.md)
            where = f"; its id names replica {home!r}, this is {self.replica_id!r}: route /session/{home}.* there"
        raise ApiError(
            "unknown_session", f"no session {sid!r} on this server (never created, deleted, or the server restarted){where}"
        )

    def _check_id(self, sid: Any) -> str:
        if not valid_id(sid):
            raise ApiError("invalid_id", f"session id {sid!r} must match [A-Za-z0-9_.-]{{1,128}}")
        return sid

    def _new_session(self, sid: str, runner: ModelRunner, seed: int, owner: str | None) -> Session:
        """Caller holds the lock."""
        if len(self._sessions) >= self.cfg.max_sessions:
            raise ApiError(
                "too_many_sessions",
                f"the server holds {len(self._sessions)} sessions, its limit (--max-sessions {self.cfg.max_sessions}); "
                "delete idle sessions or retry later",
            )
        quota = self.cfg.max_sessions_per_key
        if quota is not None and self._owned[owner] >= quota:
            who = "this API key" if owner is not None else "anonymous clients (no --api-keys)"
            raise ApiError(
                "too_many_sessions",
                f"{who} holds {self._owned[owner]} sessions, its limit (--max-sessions-per-key {quota}); "
                "delete idle sessions or retry later",
            )
        s = Session(sid, runner, seed, owner)
        self._churn += 1
        self._sessions[s.key] = s
        self._owned[owner] += 1
        self._tombstones.pop(s.key, None)
        self._g_sessions[runner.name].inc()
        return s

    def _drop(self, s: Session) -> None:
        """Caller holds the lock."""
        if self._sessions.pop(s.key, None) is not None:
            self._churn += 1
            self._owned[s.owner] -= 1
            if not self._owned[s.owner]:
                del self._owned[s.owner]
            self._g_sessions[s.runner.name].dec()

    # -- API ------------------------------------------------------------------------------
    def act(self, sid: str, msg: Any, done: Done, inline: bool = False, owner: str | None = None) -> None:
        """``inline``: the caller's thread may run the act itself (see :meth:`ModelRunner.submit`);
        only for transports whose threads may be held for one forward.  ``owner``, here and
        in every session operation: the API key name of the request (``None``: open server);
        sessions of other owners are invisible to it."""
        self._check_id(sid)
        req = parse_act(msg)
        with self._lock:
            key = table_key(sid, owner)
            s = self._sessions.get(key)
            if s is None:
                if key in self._tombstones or not req.create:
                    self._lookup(sid, owner)  # raises evicted / unknown
                runner = self._runner(req.model)
                obs = runner_obs(runner, req.obs)
                s = self._new_session(sid, runner, 0 if req.seed is None else req.seed, owner)
            else:
                self._check_same(s, req.model, req.seed)
                obs = runner_obs(s.runner, req.obs)
                if s.busy:
                    raise ApiError("session_busy", f"session {sid!r} already has a request in flight; acts are not interleaved")
            s.busy = True
            s.last_used = time.monotonic()
        self._submit(s, Job("act", s, obs, done), inline)

    def create(self, msg: Any, done: Done, owner: str | None = None) -> None:
        req = parse_create(msg)
        sid = self._check_id(req.session_id) if req.session_id is not None else pinned_session_id(self.replica_id)
        with self._lock:
            if table_key(sid, owner) in self._sessions:
                raise ApiError("session_conflict", f"session {sid!r} already exists; reset it or pick another id")
            runner = self._runner(req.model)
            obs = runner_obs(runner, req.obs) if req.obs is not None else None
            s = self._new_session(sid, runner, 0 if req.seed is None else req.seed, owner)
            if obs is not None:
                s.busy = True
        if obs is None:
            done(201, _no_work_reply(s))
            return
        self._submit(s, Job("prime", s, obs, _with_status(done, 201)))

    def reset(self, sid: str, msg: Any, done: Done, owner: str | None = None) -> None:
        self._check_id(sid)
        req = parse_reset(msg)
        with self._lock:
            s = self._lookup(sid, owner)
            if s.busy:
                raise ApiError("session_busy", f"session {sid!r} has a request in flight; reset it after the reply")
            obs = runner_obs(s.runner, req.obs) if req.obs is not None else None
            if req.seed is not None:
                s.seed = req.seed
            s.step = 0
            s.last_used = time.monotonic()
            if obs is None:
                s.state = None
            else:
                s.busy = True
        if obs is None:
            done(200, _no_work_reply(s))
            return
        self._submit(s, Job("prime", s, obs, done, fresh=True))

    def get(self, sid: str, owner: str | None = None) -> dict:
        self._check_id(sid)
        with self._lock:
            s = self._lookup(sid, owner)
            return s.summary()

    def sessions(self, owner: str | None = None) -> dict:
        """The summaries of ``owner``'s sessions (on an open server: every session)."""
        with self._lock:
            mine = [s.summary() for s in self._sessions.values() if s.owner == owner]
        return {"sessions": mine}

    def delete(self, sid: str, owner: str | None = None) -> dict:
        self._check_id(sid)
        with self._lock:
            s = self._lookup(sid, owner)
            if s.busy:
                raise ApiError("session_busy", f"session {sid!r} has a request in flight; delete it after the reply")
            self._drop(s)
        return {"session_id": sid, "model": s.runner.name, "deleted": True, "step": s.step, "replica_id": self.replica_id}

    def models(self) -> dict:
        return {"models": [r.metadata for r in self.runners.values()], "default": self.default_model, "replica_id": self.replica_id}

    def model(self, name: str) -> dict:
        if not valid_name(name):
            raise ApiError("invalid_id", f"model name {name!r} must match [A-Za-z0-9_.-]{{1,64}}")
        return self._runner(name).metadata

    def health(self) -> dict:
        with self._lock:
            n = len(self._sessions)
            busy = sum(1 for s in self._sessions.values() if s.busy)
        return {
            "status": "ok" if self._running else "stopping",
            "instance": self.instance,
            "replica_id": self.replica_id,
            "uptime_s": round(time.time() - self.started_at, 3),
            "models": list(self.runners),
            "sessions": n,
            "busy_sessions": busy,
            "max_sessions": self.cfg.max_sessions,
            "forwards": {name: r.forwards for name, r in self.runners.items()},
        }

    def session_count(self) -> int:
        return len(self._sessions)

    # -- internals ------------------------------------------------------------------------
    def _check_same(self, s: Session, model: Any, seed: int | None) -> None:
        if model is not None and model != s.runner.name:
            if not isinstance(model, str):
                raise ApiError("invalid_request", f"'model' must be a string, got {type(model).__name__}")
            raise ApiError("session_conflict", f"session {s.id!r} belongs to model {s.runner.name!r}, not {model!r}")
        if seed is not None and seed != s.seed:
            raise ApiError("session_conflict", f"session {s.id!r} has seed {s.seed}, not {seed}; reset it to change the seed")

    def _submit(self, s: Session, job: Job, inline: bool = False) -> None:
        try:
            s.runner.submit(job, inline)
        except ApiError:
            s.busy = False
            raise

    def _janitor_loop(self) -> None:
        ttl = self.cfg.session_ttl_s
        period = min(max(ttl / 4.0, 0.02), 1.0)
        last_trim, seen = time.monotonic(), self._churn
        while not self._janitor_stop.wait(period):
            self.evict_idle()
            now = time.monotonic()
            if self._churn != seen and now - last_trim >= TRIM_EVERY_S:
                # sessions came or went: hand the allocator's freed pages back to the OS, so
                # RSS follows the live session state instead of the batch temporaries' high tide
                seen, last_trim = self._churn, now
                _malloc_trim()

    def evict_idle(self) -> int:
        ttl = self.cfg.session_ttl_s
        now = time.monotonic()
        n = 0
        with self._lock:
            victims = [s for s in self._sessions.values() if not s.busy and now - s.last_used > ttl]
            for s in victims:
                self._drop(s)
                self._tombstones[s.key] = (s.runner.name, time.time())
                self._c_evicted[s.runner.name].inc()
                n += 1
            while len(self._tombstones) > self.cfg.max_tombstones:
                self._tombstones.popitem(last=False)
        if n:
            log.info("evicted %d idle session(s)", n)
        return n


TRIM_EVERY_S = 2.0
_trim_fn: Any = None


def _malloc_trim() -> None:
    """glibc's ``malloc_trim(0)`` (a no-op elsewhere); about a millisecond."""
    global _trim_fn
    if _trim_fn is None:
        try:
            import ctypes

            _trim_fn = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _trim_fn = False
    if _trim_fn:
        _trim_fn(0)


def _no_work_reply(s: Session) -> dict:
    """The reply of a create / reset that needed no forward."""
    body = s.summary()
    body.update(nfe=0, timing={"queue_ms": 0.0, "compute_ms": 0.0, "batch": 0})
    return body


def _with_status(done: Done, ok_status: int) -> Done:
    def wrapped(status: int, body: dict) -> None:
        done(ok_status if status == 200 else status, body)

    return wrapped


def runner_obs(runner: ModelRunner, obs: Any) -> "np.ndarray | dict[str, np.ndarray]":
    if runner.images:
        return check_visual_obs(obs, runner.obs_dim, runner.images)
    return check_obs(obs, runner.obs_dim)
