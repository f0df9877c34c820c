"""What the client does when its session is lost: the recovery of an act and of a reset.

A session that moved is followed first: a draining replica that handed it to another
answers ``session_moved`` naming the new one, and once it is gone, Zenoh's ``locate``
finds the holder; the act then goes there, and nothing is created again.

A session is lost when the server evicted it, restarted (it answers ``unknown_session``),
or, over Zenoh, when the replica that held it no longer answers offers and no other holds
it.  An act then

* re-creates the session and re-ladders it on the current observation, when
  ``auto_recover`` is on, or when the loss came out of an outage the act was riding out
  (``retry_s > 0``);
* else forgets the session and raises :class:`~rnrdp_client.errors.SessionLost` (the
  next request creates it again).

While the server is unavailable the act waits as :mod:`rnrdp_client.waiting` does; a
``session_busy`` refusal during that wait is the act that timed out still running there,
and is waited out too.
"""

from __future__ import annotations

from typing import Any, Callable

from rnrdp_client.errors import ServerUnavailable, SessionBusy, SessionLost, SessionMoved
from rnrdp_client.resilience import Attempts
from rnrdp_client.session import RemoteSession
from rnrdp_client.waiting import record_outage

__all__ = ["RECOVERABLE", "recover_act", "reset"]


RECOVERABLE = (SessionLost, SessionBusy, ServerUnavailable)  # what an act may recover from; the rest is raised
MAX_FOLLOWS = 4  # replicas one act follows its session to (a hand-off moves it once; more is a loop)
DRAINING_CODES = ("session_moving", "shutting_down")
# A replica seen draining that then went away without handing the session on has written it
# to its state dir: its restart brings it back, so the act waits this long before re-creating.
DRAIN_GRACE_S = 20.0


def recover_act(
    error: Exception,
    session: RemoteSession,
    payload: Any,
    obs: Any,
    *,
    auto_recover: bool,
    retry_s: float,
    server: str,
    started: float,
    outages: list[dict] | None = None,
    on_recreate: Callable[[], None] | None = None,
) -> tuple[dict, int, bool]:
    """The rest of an act whose first attempt (begun at ``started``, ``time.monotonic()``)
    failed with ``error``, one of :data:`RECOVERABLE`: ``(reply, extra_nfe, recovered)``,
    where ``extra_nfe`` is what re-laddering a re-created session cost and ``recovered``
    says one was re-created.  ``server`` names the server in errors; ``on_recreate`` is
    called before each attempt to re-create the session (counted even if it fails).
    Raises the error the act gives up on.  (The first attempt is the caller's, so an act
    that needs no recovery costs nothing here.)"""
    tries = Attempts(retry_s, "act")
    tries.begin(at=started)
    recovered, extra_nfe = False, 0
    e: Exception | None = error
    while True:
        if e is not None and _must_recreate(e, tries, session, auto_recover, retry_s, server):
            if on_recreate is not None:
                on_recreate()
            tries.recreated = True
            session.forget()
            try:
                info = session.create(first_obs=obs)
            except ServerUnavailable as ce:
                tries.failed(ce)
            else:
                extra_nfe += int(info.get("nfe", 0))
                recovered = True
        tries.begin()
        try:
            reply = session.act(payload)
        except RECOVERABLE as next_error:
            e = next_error
            continue
        record_outage(tries, outages)
        return reply, extra_nfe, recovered


def _must_recreate(e: Exception, tries: Attempts, session: RemoteSession, auto_recover: bool, retry_s: float,
                   server: str) -> bool:
    """After a failed attempt: whether to re-create the session before the next one
    (else just try again, after the backoff); raises when the act gives up."""
    if isinstance(e, SessionLost):
        if _follow(session, tries, None):  # a replica restarted under the same id; another holds the session
            return False
        # lost while the server was away (it restarted), or evicted / restarted unseen
        if not (auto_recover or (tries.failing and retry_s > 0)):
            session.forget()
            raise e
        return True
    if isinstance(e, SessionBusy):
        if not tries.failing:
            raise e
        # a retry after a timeout: the act that timed out is still running there
        tries.failed(ServerUnavailable(session.transport.url, f"the timed-out act is still in flight ({e.message})"))
        return False
    assert isinstance(e, ServerUnavailable)
    if isinstance(e, SessionMoved) and _follow(session, tries, e.moved_to):
        tries.note(e)  # no backoff: the new holder has it now
        return False
    if getattr(e, "code", None) in DRAINING_CODES:
        tries.saw_drain = True
    gone = session.replica_gone()
    if not gone:
        if _follow(session, tries, None):  # its replica is up but does not answer for it: another holds it
            tries.note(e)
            return False
        tries.failed(e)  # sleeps, or raises after retry_s
        return False
    tries.note(e)
    if _follow(session, tries, None):
        return False
    if tries.saw_drain and tries.spent() < min(retry_s, DRAIN_GRACE_S):
        # the replica drained before it went: the session is in its state dir, back when it is
        tries.failed(e)
        return False
    if not (auto_recover or retry_s > 0):
        raise session.lost_with_replica(gone, server) from None
    return True


def _follow(session: RemoteSession, tries: Attempts, to: str | None) -> bool:
    """Send the session's next attempt to replica ``to`` (``None``: the one that answers
    ``locate``) if that is another than now, at most MAX_FOLLOWS times an act."""
    if tries.follows >= MAX_FOLLOWS or not session.follow(to):
        return False
    tries.follows += 1
    return True


def reset(session: RemoteSession, seed: int | None, first_obs: Any) -> dict | None:
    """A new episode (fresh buffer and history; ``seed`` if given, laddered on
    ``first_obs`` if given).  A session the server no longer holds is as good as a fresh
    one: it is forgotten, and created on ``first_obs`` if given (else at the next act)."""
    if not session.live:
        return session.create(first_obs) if first_obs is not None else None
    try:
        return session.reset(seed, first_obs)
    except SessionLost:
        pass
    except ServerUnavailable:
        if session.replica_gone() is None:
            raise
    session.forget()
    return session.create(first_obs) if first_obs is not None else None
