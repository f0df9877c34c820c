"""Waiting for the server to come up, or back: a call retried while the server is
unavailable, with the backoff and deadline of :class:`~rnrdp_client.resilience.Attempts`.

``retry_s == 0`` tries once.  An outage that a call rode out is appended to the caller's
``outages`` list as :meth:`Attempts.outage` describes it.
"""

from __future__ import annotations

from typing import Any, Callable, TypeVar

from rnrdp_client.errors import ServerUnavailable
from rnrdp_client.resilience import Attempts

__all__ = ["until_up", "record_outage"]

T = TypeVar("T")


def record_outage(tries: Attempts, outages: list[dict] | None) -> None:
    """Append what ``tries`` cost to ``outages``, if anything failed."""
    if outages is not None:
        o = tries.outage()
        if o is not None:
            outages.append(o)


def until_up(retry_s: float, op: str, call: Callable[..., T], *args: Any, outages: list[dict] | None = None) -> T:
    """``call(*args)``, a :class:`ServerUnavailable` retried with backoff for up to
    ``retry_s`` seconds from the first failure; then the last one, saying how long it
    tried.  Any other error goes through at once."""
    tries = Attempts(retry_s, op)
    while True:
        tries.begin()
        try:
            out = call(*args)
        except ServerUnavailable as e:
            tries.failed(e)
            continue
        record_outage(tries, outages)
        return out
