"""Which jobs run in a model's next forward, and when its worker may stop waiting for more.

Pure bookkeeping: no torch, no threads, no clock.  Every method that needs the time takes
it (``now``, in seconds of one monotonic clock, ``time.perf_counter`` on the server), so
the whole policy can be driven by a fake clock (``tests/server/test_scheduler.py``).  The
worker (:mod:`rnrdp_server.worker`) calls it under its own lock.

The decisions:

* **Batching window.**  An idle worker that gets a job may wait for the other recently
  active sessions of the model to send theirs, so closed-loop clients are batched
  together: up to ``max_wait_s``, or ``max_wait_frac`` of the last forward's time when
  that is longer (a wait is worth more when the forward it fills is long), and only while
  some session is predicted back before the deadline and the batch is not full.  A lone
  session never waits.
* **Think times.**  Each session's reply -> next request time is tracked (an EMA on the
  session); a closed-loop client is expected at ``t_done + think``.  One already overdue
  by more than a wait is not worth waiting for (sessions driven one after another by a
  single process are late and early by turns), and one overdue by more than its usual
  think time (plus the wait) counts as idle and is forgotten.
* **Who rides.**  At most ``max_batch`` sessions per forward: one-NFE acts first (they
  answer a control loop now), then the rest oldest first; a job waiting longer than
  :data:`STARVE_S` is served regardless, so laddering never starves.
* **Inline.**  A job may run on the submitting thread when the worker is idle, nothing
  is queued, and no other session is expected back within the wait.
* **Idle.**  The worker counts as idle from the moment it answers its last open job, so
  a lone session's next act may run inline even before the worker is back waiting.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any, Callable

STARVE_S = 0.5

Done = Callable[[int, dict], None]  # (HTTP status, reply body), called exactly once


@dataclass(eq=False, slots=True)  # slots: one is made per act
class Job:
    """One request on a session: an ``act``, or a ``prime`` (create / reset with an obs); or
    the worker's own ``bg`` job, a session's background forwards (:mod:`rnrdp_server.worker`)."""

    kind: str  # "act" | "prime" | "bg"
    session: Any  # rnrdp_server.sessions.Session (the scheduler reads key, t_done, think)
    obs: Any  # (C_o,) float32, or check_visual_obs's map of arrays
    done: Done
    fresh: bool = False  # replace the session's state by a fresh one first (reset)
    t_submit: float = 0.0  # stamped by the worker's submit
    t_start: float | None = None
    nfe: int = 0
    remaining: int = 1  # estimated forwards left (scheduling only)
    batch: int = 0  # largest forward this job rode in
    seq: int = 0
    by_worker: bool = False  # taken by the worker (counted in Scheduler.open)
    epoch: int = 0  # background jobs: the session's epoch when made (a reset ends them)
    cancelled: bool = False  # background jobs: dropped before their next forward
    counted: bool = False  # background jobs: counted in the worker's background_jobs
    then: "Job | None" = None  # the act that waited behind this one, submitted once this one is answered


class Scheduler:
    """The queue and the batching decisions of one served model (not thread-safe: the
    worker's lock guards every call)."""

    def __init__(self, max_batch: int, max_wait_s: float, max_wait_frac: float):
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_wait_frac = max_wait_frac
        self.pending: collections.deque[Job] = collections.deque()
        self.recent: dict[str, Any] = {}  # sessions answered lately and not back yet
        self.busy = False  # the worker holds jobs (waiting for a batch or computing)
        self.open = 0  # jobs the worker took and has not answered yet
        self.inline = False  # a transport thread is running a job inline
        self.fwd_s = 0.0  # wall time of the latest forward
        self._seq = 0

    # -- arrivals ----------------------------------------------------------------------------
    def wait_s(self) -> float:
        """The longest an idle worker waits to fill a forward."""
        return max(self.max_wait_s, self.max_wait_frac * self.fwd_s)

    def arrive(self, job: Job) -> None:
        """``job`` came in at ``job.t_submit``: learn its session's think time, number it."""
        s = job.session
        if s.t_done is not None:  # think time of this closed loop: reply -> next request
            sample = min(job.t_submit - s.t_done, 1.0)
            s.think = sample if s.think is None else 0.7 * s.think + 0.3 * sample
        self.recent.pop(s.key, None)
        self._seq += 1
        job.seq = self._seq

    def idle(self) -> bool:
        """Nobody holds work: neither the worker, nor an inline run, nor the queue."""
        return not (self.busy or self.inline or self.pending)

    def claim_inline(self, now: float) -> bool:
        """Whether an idle model's job may run inline now (no one else is expected back
        within the wait); claims the inline slot if so."""
        if self.busy or self.inline or self.pending:  # not idle()
            return False
        if self.recent and self.coming_soon(now, now + self.wait_s()):  # (a lone session is not in recent)
            return False
        self.inline = True
        return True

    def inline_done(self) -> None:
        self.inline = False

    def enqueue(self, job: Job) -> None:
        self.pending.append(job)

    # -- the worker's batching window ---------------------------------------------------------
    def coming_soon(self, now: float, deadline: float) -> bool:
        """Whether a recently answered session is predicted back before ``deadline``;
        forgets the ones that went quiet (see the module docstring)."""
        slack = self.wait_s()
        soon, stale = False, []
        for key, s in self.recent.items():
            think = s.think if s.think is not None else slack
            if now - s.t_done > 2 * think + slack:
                stale.append(key)
            elif now - slack <= s.t_done + think <= deadline:
                soon = True
        for key in stale:
            del self.recent[key]
        return soon

    def has_work(self) -> bool:
        """Whether an idle worker has something to take (an inline run holds the model)."""
        return bool(self.pending) and not self.inline

    def open_window(self, now: float) -> float | None:
        """The idle worker starts a batch at ``now``: the deadline up to which it may wait
        for more jobs (``None``: no waiting)."""
        self.busy = True
        wait = self.wait_s()
        if wait > 0 and self.pending:
            return max(self.pending[0].t_submit, now) + wait
        return None

    def keep_waiting(self, now: float, deadline: float) -> bool:
        """Whether the worker should go on waiting at ``now`` for the window ending at
        ``deadline``: the batch is not full and someone is predicted back by then."""
        return len(self.pending) < self.max_batch and now < deadline and self.coming_soon(now, deadline)

    def take(self) -> list[Job]:
        """The queued jobs the worker admits now (at most ``4 * max_batch``)."""
        cap = 4 * self.max_batch
        new = []
        while self.pending and len(new) < cap:
            new.append(self.pending.popleft())
        for j in new:
            j.by_worker = True
        self.open += len(new)
        return new

    def worker_idle(self) -> None:
        """The worker holds no job and is about to wait for one."""
        self.busy = False

    # -- the next forward -------------------------------------------------------------------
    def pick(self, inflight: list[Job], now: float) -> tuple[list[Job], list[Job]]:
        """``(riding, waiting)``: the jobs of the next forward (at most ``max_batch``) and
        the rest, in order (see the module docstring)."""
        if len(inflight) <= self.max_batch:
            return inflight, []
        order = sorted(inflight, key=lambda j: (j.remaining > 1 and now - j.t_submit < STARVE_S, j.seq))
        return order[: self.max_batch], order[self.max_batch :]

    def forwarded(self, seconds: float) -> None:
        """A forward took ``seconds`` (it sizes the next window)."""
        self.fwd_s = seconds

    # -- completions ------------------------------------------------------------------------
    def answered(self, job: Job, now: float | None) -> None:
        """``job`` is answered; ``now`` (``None`` for a failure) is when its session's
        client gets its reply, which starts its think time."""
        if now is not None:
            job.session.t_done = now
            self.recent[job.session.key] = job.session
        if job.by_worker:
            job.by_worker = False
            self.open -= 1
            if self.open == 0 and not self.pending:
                # idle before the reply goes out: a lone session's next act may run inline
                # even if it arrives before the worker is back waiting
                self.busy = False
