"""Riding out a server outage: retries with backoff up to a deadline, and the record of
what the outage cost.

:class:`Attempts` follows one client call through its failed attempts.  Each
``ServerUnavailable`` sleeps a backoff (50 ms doubling to 1 s) and tries again until
``retry_s`` seconds have passed since the first failure began (the last try on the
deadline); then it raises a
``ServerUnavailable`` that says how long it tried, how often, and the last reason.
:meth:`Attempts.outage` is the record a call that got through after all leaves in
``PolicyClient.outages``.
"""

from __future__ import annotations

import time

from rnrdp_client.errors import ServerUnavailable

BACKOFF_FIRST_S = 0.05
BACKOFF_MAX_S = 1.0


class Attempts:
    """The attempts of one call.  ``begin()`` before each; ``failed(e)`` after a
    ``ServerUnavailable``: it sleeps and returns when another attempt is due, or raises."""

    def __init__(self, retry_s: float, op: str):
        self.retry_s = float(retry_s)
        self.op = op
        self.n_failed = 0
        self.first_reason: str | None = None
        self.recreated = False
        self.follows = 0  # replicas the session was followed to (rnrdp_client.recovery)
        self.saw_drain = False  # a failure of these attempts said the replica was draining
        self._t_attempt = 0.0
        self._t_first: float | None = None
        self._wall_first: float | None = None
        self._delay = BACKOFF_FIRST_S

    def begin(self, at: float | None = None) -> None:
        """An attempt starts now, or started at ``at`` (``time.monotonic()``: one made
        before these attempts were counted)."""
        self._t_attempt = time.monotonic() if at is None else at

    @property
    def failing(self) -> bool:
        return self._t_first is not None

    def note(self, e: ServerUnavailable) -> None:
        """Count a failed attempt (the outage starts with the first)."""
        if self._t_first is None:
            self._t_first, self._wall_first = self._t_attempt, time.time()
            self.first_reason = e.reason
        self.n_failed += 1

    def spent(self) -> float:
        """Seconds since the first failure began (0 before any)."""
        return 0.0 if self._t_first is None else time.monotonic() - self._t_first

    def failed(self, e: ServerUnavailable) -> None:
        """:meth:`note`, then sleep the backoff; raise instead once ``retry_s`` is spent."""
        self.note(e)
        if self.retry_s <= 0:
            raise e
        spent = time.monotonic() - self._t_first
        if spent >= self.retry_s:
            raise ServerUnavailable(
                e.url,
                f"gave up after {spent:.1f} s and {self.n_failed} failed attempt{'s' if self.n_failed != 1 else ''} "
                f"(retry_s={self.retry_s:g}); last: {e.reason}",
            ) from None
        time.sleep(min(self._delay, self.retry_s - spent))  # the last attempt lands on the deadline
        self._delay = min(2 * self._delay, BACKOFF_MAX_S)

    def outage(self) -> dict | None:
        """What the failures cost, once the call got through: ``None`` if nothing failed."""
        if self._t_first is None:
            return None
        return {
            "op": self.op,
            "started_at": self._wall_first,
            "seconds": time.monotonic() - self._t_first,
            "failed_attempts": self.n_failed,
            "error": self.first_reason,
            "session_recreated": self.recreated,
        }


def summarize_outages(outages: list[dict]) -> dict:
    """``{count, seconds_lost, sessions_recreated, longest_s}`` over outage records."""
    secs = [float(o.get("seconds", 0.0)) for o in outages]
    return {
        "count": len(outages),
        "seconds_lost": round(sum(secs), 3),
        "sessions_recreated": sum(1 for o in outages if o.get("session_recreated")),
        "longest_s": round(max(secs), 3) if secs else 0.0,
    }
