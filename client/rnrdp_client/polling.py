"""How the calling thread waits for one reply: poll a while, then sleep in the kernel.

``wait`` is one of :data:`WAITS`:

* ``"auto"`` (the default) polls for the first 50 ms of a call (:data:`AUTO_SPIN_S`),
  then sleeps.  At most one call per spare core polls at once (a process on ``n`` usable
  cores lets ``n - 1`` calls poll; the others, and every call on one core, sleep at once).
* ``"spin"`` polls for the whole call, whatever else the process does.
* ``"block"`` always sleeps.

Polling yields the core to any other runnable thread between polls.  It keeps the CPU
awake, so the reply is seen a wake-up sooner (0.1-0.2 ms on a virtual machine, where
waking an idle vCPU is slow) at the price of a busy core while the call lasts.
"""

from __future__ import annotations

import os
import queue
import select
import socket
import time

__all__ = ["WAITS", "AUTO_SPIN_S", "Poll", "check_wait", "usable_cores", "poll_readable", "polled_replies"]

WAITS = ("auto", "spin", "block")
AUTO_SPIN_S = 0.05  # "auto" polls this long, then sleeps (a DP re-plan may take far longer)


def check_wait(wait: str) -> str:
    """``wait``, or ValueError unless it is one of :data:`WAITS`."""
    if wait not in WAITS:
        raise ValueError(f"wait must be one of {WAITS}, got {wait!r}")
    return wait


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _spin_slots() -> "queue.SimpleQueue | None":
    """Process-wide: "auto" calls poll only while a core is left for everything else (none
    on one core).  A queue of tokens rather than a Semaphore: taking one and giving it back
    are one C call each, where a Semaphore runs a Condition's Python on every act."""
    n = usable_cores() - 1
    if n < 1:
        return None
    slots: queue.SimpleQueue = queue.SimpleQueue()
    for _ in range(n):
        slots.put(True)
    return slots


_SPIN_SLOTS = _spin_slots()


class Poll:
    """How one call waits: ``seconds`` of polling (0: sleep at once), then sleeping.  As
    a context manager it holds an "auto" call's spin slot for the call."""

    __slots__ = ("seconds", "_slot")

    def __init__(self, wait: str, timeout_s: float):
        self._slot = False
        if wait == "spin":
            self.seconds = timeout_s
        elif wait == "auto" and _SPIN_SLOTS is not None:
            try:
                _SPIN_SLOTS.get_nowait()
            except queue.Empty:  # every spare core polls for another call already
                self.seconds = 0.0
            else:
                self._slot = True
                self.seconds = min(AUTO_SPIN_S, timeout_s)
        else:
            self.seconds = 0.0

    def __enter__(self) -> "Poll":
        return self

    def __exit__(self, *exc) -> None:
        if self._slot:
            self._slot = False
            _SPIN_SLOTS.put(True)


def poll_readable(sock: socket.socket, seconds: float) -> bool:
    """Poll up to ``seconds`` for bytes on ``sock``; whether they came."""
    deadline = time.perf_counter() + seconds
    fd = sock.fileno()
    while not select.select((fd,), (), (), 0)[0]:
        if time.perf_counter() > deadline:
            return False
        os.sched_yield()
    return True


def polled_replies(handler, zerror: type, seconds: float):
    """The replies of a Zenoh query: polled for up to ``seconds``, then waited for; ends
    when the query is finalised (its last reply, or its timeout)."""
    deadline = time.perf_counter() + seconds
    while True:
        try:
            r = handler.try_recv()
        except zerror:  # empty and closed
            return
        if r is not None:
            yield r
        elif time.perf_counter() > deadline:
            break
        else:
            os.sched_yield()
    yield from handler
