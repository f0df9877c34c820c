"""One served model's worker thread: admits jobs, runs forwards, answers every job once.

Each worker iteration

1. takes the queued jobs (:meth:`Scheduler.take <rnrdp_server.scheduler.Scheduler.take>`,
   at most one per session: the engine refuses a second one with 409) and pushes each
   job's observation into its session;
2. lets the scheduler pick up to ``max_batch`` sessions that need a network evaluation,
   and runs exactly one forward over them (:class:`~rnrdp_server.executor.Executor`);
3. answers every job whose session no longer needs a forward right away; laddering
   sessions stay in flight for the next iterations.

A transport may offer a job for *inline* execution (Zenoh does): when the model is idle,
no other session is expected back within the wait, and the act needs at most one
forward, the submitting thread runs it itself.  That saves two thread hand-offs
(submit -> worker -> reply) on the latency-critical single-session path; the thread is
held for at most one forward.

Every successful job, wherever it ran (admission, after a forward, inline), is answered by
:meth:`ModelRunner._complete`; every failed one by :meth:`ModelRunner._refuse`.  A
session's actions depend only on its seed and observations (counter-based noise), so
neither batching nor the inline path changes results.

**Background forwards.**  A policy with :attr:`~rnrdp.policy.Policy.background` (DP
``async`` / ``rtc``, RNR-DP ``pipelined``) may owe a session forwards that no act is
waiting for yet.  After answering a job the worker gives such a session one background
job (kind ``"bg"``, never answered) that rides in the next forwards beside the acts, until
the session wants no more.  An act that needs those forwards takes the job's place; a
deleted, evicted, reset or draining session's job is dropped before its next forward, and
its result is never written back.  These models take no inline path (the worker owns
every state that has background work).
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np
import torch

from rnrdp_server.config import ServeConfig
from rnrdp_server.errors import ApiError
from rnrdp_server.executor import executor_for
from rnrdp_server.metrics import Metrics
from rnrdp_server.replies import act_reply, primed_reply
from rnrdp_server.scheduler import Job, Scheduler
from rnrdp_server.validate import ImageSpec, obs_checker

log = logging.getLogger("rnrdp_server")


def _no_reply(status: int, body: dict) -> None:
    """A background job answers nobody."""


class ModelRunner:
    """One served model (:class:`rnrdp_server.engine.ServedModel`): its worker thread, its
    scheduler, its executor."""

    def __init__(self, model, cfg: ServeConfig, metrics: Metrics):
        self.model = model
        self.name = model.name
        self.policy = model.policy
        self.cfg = cfg
        self.metrics = metrics
        pc = model.policy.cfg
        self.obs_dim = int(pc.obs_dim)
        self.images: ImageSpec = {
            k: (tuple(shp), np.dtype(np.uint16 if k.endswith("_depth") else np.uint8))
            for k, shp in zip(pc.image_keys, pc.image_shapes)
        }
        self.check_obs = obs_checker(self.obs_dim, self.images)  # obs -> checked obs, or ApiError
        self._meta = model.metadata()
        self._meta["replica_id"] = cfg.replica_id
        # Per-act critical sections take the lock itself (a C call), not the Condition
        # (whose __enter__ / __exit__ are Python); wait and notify need the Condition.
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.scheduler = Scheduler(cfg.max_batch, cfg.max_wait_ms / 1000.0, cfg.max_wait_frac)
        delay_s = cfg.forward_delay_ms / 1000.0
        self.executor = executor_for(model.policy, cfg.shards, cfg.min_shard, delay_s, self.name)
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"rnrdp-worker-{self.name}", daemon=True)
        self._tally = metrics.tally(self.name)
        self.forwards = 0
        self.background = bool(getattr(model.policy, "background", False))
        self.background_jobs = 0  # background jobs in flight (the worker's own count)
        self._bg_new: list[Job] = []  # background jobs made by _complete, joined to the inflight list by the loop
        self._bg_paused = False
        self.session_lock = threading.Lock()  # the engine's session lock once served (Engine sets it)

    @property
    def metadata(self) -> dict:
        return self._meta

    def _groups(self, jobs: list) -> list[list]:
        return self.executor.groups(jobs)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self, warmup: bool = True) -> None:
        self._warm = threading.Event()
        self._do_warmup = warmup
        self._thread.start()

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self._warm.wait(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        self.executor.stop()

    # -- submission -----------------------------------------------------------------------------
    def submit(self, job: Job, inline: bool = False) -> None:
        """Queue ``job`` for the worker, or with ``inline`` run it on this thread when the
        model is idle and nobody else is expected (see the module docstring)."""
        job.t_submit = now = time.perf_counter()
        sch = self.scheduler
        with self._lock:
            if self._stopping:
                raise ApiError("shutting_down", "the server is stopping")
            sch.arrive(job)
            here: int | None = None
            if inline and self.cfg.inline and sch.idle():
                here = self._inline_forwards(job)
                if here is not None and not sch.claim_inline(now):
                    here = None
            if here is None:
                sch.enqueue(job)
                self._cond.notify()
        if here is not None:
            self._run_inline(job, here)

    def wait_behind(self, job: Job, limit: int) -> bool:
        """Queue act ``job`` behind its busy session's act in flight (answered in arrival
        order once those before it are); False if the session is free after all, or if
        ``limit`` acts are in flight already (the caller decides which it was)."""
        s = job.session
        with self._lock:
            if not s.busy or len(s.waiting) + 1 >= limit:
                return False
            s.waiting.append(job)
            return True

    def _next_of(self, j: Job) -> None:
        """Caller holds the lock; ``j``'s session is answered: the act waiting behind it
        becomes the one in flight (``j.then``, submitted after ``j``'s reply), or the
        session is free."""
        s = j.session
        if s.waiting:
            j.then = s.waiting.popleft()
        else:
            s.busy = False

    def _advance(self, j: Job) -> None:
        """After ``j``'s reply: submit the act that waited behind it (refused in turn, with
        those behind it, if the server is stopping)."""
        nxt = j.then
        if nxt is None:
            return
        try:
            self.submit(nxt)
        except ApiError as e:
            self._refuse(nxt, e)

    def _inline_forwards(self, job: Job) -> int | None:
        """The forwards (0 or 1) an act needs if it may run inline, else ``None``."""
        s = job.session
        if job.kind != "act" or job.fresh or s.state is None or self.background:
            return None
        n = s.next_forwards
        if n is None:
            n = self.executor.forwards_before_action(s.state)
        return n if n <= 1 else None

    def _run_inline(self, job: Job, forwards: int) -> None:
        """The single-session path, straight through: observe, at most one forward, reply.
        ``forwards`` comes from the session's status, so after it the action is ready (if
        not, ``pop_action`` refuses and the act fails cleanly)."""
        ex = self.executor
        counted = False
        try:
            with torch.inference_mode():
                st = job.session.state
                fwd_s = 0.0
                try:
                    ex.observe(st, [job.obs])
                    t0 = job.t_start = time.perf_counter()
                    if forwards:
                        ex.forward([st])
                        fwd_s = time.perf_counter() - t0
                        self.scheduler.forwarded(fwd_s)
                        job.nfe, job.batch = 1, 1
                except Exception as e:  # noqa: BLE001 - keep serving everyone else
                    log.exception("inline act failed on model %s", self.name)
                    self._fail([job], "forward failed", e)
                    return
                timing = self._complete([job], tally=False)
                s = job.session
                if s.state is st and job.then is None:  # off the critical path: what the next act will need
                    # (not with an act that waited behind this one: the worker has it already)
                    s.next_forwards = ex.forwards_before_action(st)
                if timing:  # one locked update for the act, its forward and the inline count
                    self.forwards += forwards
                    self._tally.inline_act(timing[0][0], timing[0][1], fwd_s if forwards else None)
                    counted = True
                elif forwards:
                    self._count_forward(1, fwd_s)
        finally:
            if not counted:
                self._tally.inline.inc()
            with self._lock:
                self.scheduler.inline_done()
                if self.scheduler.pending:
                    self._cond.notify()

    # -- the worker loop ------------------------------------------------------------------------
    def _take(self, have_inflight: bool) -> list[Job] | None:
        """Block for work; ``None`` means stop."""
        sch = self.scheduler
        with self._cond:
            if not have_inflight:
                sch.worker_idle()
                while not sch.has_work() and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return None
                deadline = sch.open_window(time.perf_counter())
                if deadline is not None:
                    # the idle worker waits at most the window, and only for sessions predicted back by then
                    while not self._stopping:
                        now = time.perf_counter()
                        if not sch.keep_waiting(now, deadline):
                            break
                        self._cond.wait(deadline - now)
            elif self._stopping:
                return None
            return sch.take()

    def _run(self) -> None:
        with torch.inference_mode():
            if self._do_warmup:
                self.executor.warmup()
            self._warm.set()
            inflight: list[Job] = []
            while True:
                new = self._take(bool(inflight))
                if new is None:
                    break
                if new:
                    inflight.extend(self._admit(new))
                if self.background:
                    inflight = self._live(inflight + self._take_bg())
                if inflight:
                    inflight = self._step(inflight)
                    if self._bg_new:
                        inflight += self._take_bg()
            with self._cond:
                rest, self.scheduler.pending = list(self.scheduler.pending), collections.deque()
            for j in inflight + rest:
                if j.kind != "bg":
                    self._refuse(j, ApiError("shutting_down", "the server stopped before this request finished"))

    def _admit(self, jobs: list[Job]) -> list[Job]:
        """Push each job's observation; answer the ones that need no forward; returns the
        others."""
        ex = self.executor
        try:
            for j in jobs:
                s = j.session
                if s.state is None or j.fresh:
                    s.state = ex.new_state(s.seed)
            batch = ex.stack_states([j.session.state for j in jobs])
            ex.observe(batch, [j.obs for j in jobs])
            status = ex.status(batch)
            parts = ex.split(batch, len(jobs))
        except Exception as e:  # noqa: BLE001 - keep serving everyone else
            log.exception("observe failed on model %s", self.name)
            self._fail(jobs, "observe failed", e)
            return []
        now = time.perf_counter()
        need, ready = [], []
        for j, part, f, w, r in zip(jobs, parts, status.needs_forward, status.discards_head, status.forwards_left):
            j.session.state = part
            if (j.kind == "act" and f) or (j.kind == "prime" and w):
                j.remaining = r - 1 if j.kind == "prime" else r
                if j.session.bg is not None:  # this act waits for the background forwards: it runs them itself
                    j.session.bg.cancelled = True
                    j.session.bg = None
                need.append(j)
            else:
                j.t_start = now
                ready.append(j)
        if ready:
            self._complete(ready)
        return need

    def _step(self, inflight: list[Job]) -> list[Job]:
        """One forward over up to ``max_batch`` sessions; returns the jobs still in flight."""
        todo, wait = self.scheduler.pick(inflight, time.perf_counter())
        n = len(todo)
        t0 = time.perf_counter()
        for j in todo:
            if j.t_start is None:
                j.t_start = t0
        ex = self.executor
        try:
            groups = ex.groups(todo)
            batches = [ex.stack_states([j.session.state for j in g]) for g in groups]
            ex.forward(batches)
            t1 = time.perf_counter()
            self.scheduler.forwarded(t1 - t0)
        except Exception as e:  # noqa: BLE001
            log.exception("forward failed on model %s (batch %d)", self.name, n)
            self._fail(todo, "forward failed", e)  # possibly half-updated: the sessions start over
            return wait
        still = []
        for g, batch in zip(groups, batches):
            still += self._after_forward(g, batch, n)
        self._count_forward(n, t1 - t0)  # after the replies: bookkeeping is off the critical path
        return still + wait

    def _after_forward(self, todo: list[Job], batch, n: int) -> list[Job]:
        """Answer the jobs of one shard whose forward is done; returns those still in flight."""
        try:
            status = self.executor.status(batch)
        except Exception as e:  # noqa: BLE001
            log.exception("status failed on model %s", self.name)
            self._fail(todo, "forward failed", e)
            return []
        done_flags = [
            (not f) if j.kind == "act" else (not w) for j, f, w in zip(todo, status.needs_forward, status.discards_head)
        ]
        if self.background:
            bg = self.policy.wants_background(batch).tolist()
            done_flags = [not b if j.kind == "bg" else d for j, d, b in zip(todo, done_flags, bg)]
        for j in todo:
            j.nfe += 1
            j.remaining = max(1, j.remaining - 1)
            if n > j.batch:
                j.batch = n
        still = [j for j, d in zip(todo, done_flags) if not d]
        if len(todo) > 1 and all(done_flags) and all(j.kind == "act" for j in todo):
            # the steady state: every session relays once and gets its action -- pop batched
            self._complete(todo, batch)
            return []
        primes, acts = [], []
        for j, part, d in zip(todo, self.executor.split(batch, len(todo)), done_flags):
            if j.kind == "bg":
                self._bg_written(j, part)
                continue
            j.session.state = part
            if d:
                (acts if j.kind == "act" else primes).append(j)
        if primes or acts:
            self._complete(primes + acts)
        return [j for j in still if j.kind != "bg" or not j.cancelled]

    # -- background forwards (module docstring) ------------------------------------------------
    def pause_background(self) -> None:
        """Drop every background job before its next forward, and make no more (drain)."""
        self._bg_paused = True
        with self._cond:
            self._cond.notify()

    def _spawn_bg(self, jobs: list[Job]) -> None:
        """Answered ``jobs``' sessions that owe background forwards get a job each."""
        if self._bg_paused:
            return
        for j in jobs:
            s = j.session
            if s.bg is None and not s.closed and s.state is not None and bool(self.policy.wants_background(s.state)[0]):
                # remaining=2 and the last seq: behind every one-NFE act in Scheduler.pick
                bg = Job("bg", s, None, _no_reply, epoch=s.epoch, counted=True, t_submit=time.perf_counter(),
                         remaining=2, seq=1 << 62)
                s.bg = bg
                self.background_jobs += 1
                self._bg_new.append(bg)

    def _take_bg(self) -> list[Job]:
        new, self._bg_new = self._bg_new, []
        return new

    def _bg_valid(self, j: Job) -> bool:
        s = j.session
        return not (j.cancelled or self._bg_paused or s.closed or s.epoch != j.epoch or s.state is None)

    def _live(self, inflight: list[Job]) -> list[Job]:
        """``inflight`` without the background jobs that must not run (module docstring)."""
        out = []
        for j in inflight:
            if j.kind == "bg" and not self._bg_valid(j):
                self._bg_end(j)
                continue
            out.append(j)
        return out

    def _bg_written(self, j: Job, part) -> None:
        """A background job's forward is done (``part``: the session's new state; ``None``:
        it failed): written back unless the session moved on meanwhile; the job ends once
        the session owes nothing more."""
        s = j.session
        with self.session_lock:  # a reset or delete on a transport thread cannot slip in between
            if self._bg_valid(j):
                s.state = part
                s.nfe_total += 1
        if part is None or not self._bg_valid(j) or not bool(self.policy.wants_background(part)[0]):
            self._bg_end(j)

    def _bg_end(self, j: Job) -> None:
        j.cancelled = True
        if j.session.bg is j:
            j.session.bg = None
        if j.counted:
            j.counted = False
            self.background_jobs -= 1

    def _count_forward(self, n: int, seconds: float) -> None:
        self.forwards += 1
        self._tally.forwarded(n, seconds)

    # -- the one completion path ----------------------------------------------------------------
    def _complete(self, jobs: list[Job], batch=None, tally: bool = True) -> list[tuple[float, float]]:
        """Answer ``jobs``, whose sessions need no forward now: an act pops its action, a
        prime reports its session.  ``batch``, when given, stacks every job's state in
        order (all acts): their actions are popped in one go and the sessions get their
        states back before any is released (a reset or GET may come in as soon as one
        is).  Without it each job's session holds its own state and is answered in turn.
        The metrics wait until the replies are out; the answered acts' ``(queue_s,
        compute_s)`` are returned, and recorded here unless ``tally`` is False (the inline
        path records them with its forward, under the same lock)."""
        answered: list[tuple[Job, dict]] = []
        if batch is not None:
            try:
                actions = self.executor.pop_actions(batch)
            except Exception as e:  # noqa: BLE001
                log.exception("pop_action failed on model %s", self.name)
                self._fail(jobs, "pop_action failed", e)
                return []
            t = time.perf_counter()
            bodies = [self._act_body(j, actions[i], t) for i, j in enumerate(jobs)]
            if len(jobs) > 1:
                for j, part in zip(jobs, batch.split()):
                    j.session.state = part
            now_mono = time.monotonic()
            for j, body in zip(jobs, bodies):
                self._release(j, now_mono)
                self._reply(j, 200, body)
                self._advance(j)
            answered = list(zip(jobs, bodies))
        else:
            for j in jobs:
                if j.kind == "act":
                    try:
                        actions = self.executor.pop_actions(j.session.state)
                    except Exception as e:  # noqa: BLE001
                        log.exception("pop_action failed on model %s", self.name)
                        self._fail([j], "pop_action failed", e)
                        continue
                    body = self._act_body(j, actions[0], time.perf_counter())
                    self._release(j, time.monotonic())
                    answered.append((j, body))
                else:
                    t = time.perf_counter()
                    self._release(j, time.monotonic())
                    body = primed_reply(j.session, j.nfe, j.t_start - j.t_submit, t - j.t_start, j.batch)
                self._reply(j, 200, body)
                self._advance(j)
        if self.background:
            self._spawn_bg(jobs)
        timings = [(body["timing"]["queue_ms"] / 1e3, body["timing"]["compute_ms"] / 1e3) for _, body in answered]
        if tally and timings:
            self._tally.acts(timings)
        return timings

    def _act_body(self, j: Job, action: np.ndarray, t: float) -> dict:
        s = j.session
        step = s.step
        s.step += 1
        return act_reply(s, step, action, j.nfe, j.t_start - j.t_submit, t - j.t_start, j.batch)

    def _release(self, j: Job, now_mono: float) -> None:
        """A successful job's session: free for its next request."""
        s = j.session
        s.nfe_total += j.nfe
        s.last_used = now_mono
        s.next_forwards = None  # unknown until the inline path works it out
        t_done = time.perf_counter()
        with self._lock:  # an inline run and the worker both get here
            self.scheduler.answered(j, t_done)
            self._next_of(j)  # before replying: the client may send its next act at once

    def _fail(self, jobs: list[Job], what: str, e: Exception) -> None:
        """``jobs`` broke in ``what``: their sessions start over (their states may be
        half-updated) and each gets a 500."""
        for j in jobs:
            if j.kind == "bg":
                self._bg_written(j, None)
                continue
            j.session.state = None
            self._refuse(j, ApiError("internal_error", f"{what}: {type(e).__name__}: {e}"))

    def _refuse(self, j: Job, err: ApiError) -> None:
        s = j.session
        s.last_used = time.monotonic()
        with self._lock:
            self.scheduler.answered(j, None)
            self._next_of(j)
        self._reply(j, err.status, err.body())
        self._advance(j)

    def _reply(self, j: Job, status: int, body: dict) -> None:
        try:
            j.done(status, body)
        except Exception:  # noqa: BLE001 - a broken transport callback must not kill the worker
            log.exception("reply callback failed")
