"""The session table: who holds which session, quotas, tombstones, idle eviction.

A :class:`Session` is one client's ``B = 1`` policy state plus its bookkeeping.  The
:class:`SessionTable` owns every session of a server under :func:`table_key` (ids are per
API key owner), enforces ``--max-sessions`` / ``--max-sessions-per-key``, remembers evicted
ids for a while (tombstones: "evicted" instead of "unknown"), and runs the janitor thread
that evicts idle sessions and trims the allocator.  It never runs a forward.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Iterator

from rnrdp_client.replicas import replica_of
from rnrdp_server.errors import ApiError
from rnrdp_server.replies import session_summary

if TYPE_CHECKING:
    from rnrdp_server.config import ServeConfig
    from rnrdp_server.metrics import Metrics
    from rnrdp_server.worker import ModelRunner

log = logging.getLogger("rnrdp_server")

TRIM_EVERY_S = 2.0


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
        "closed",
        "bg",
        "epoch",
        "waiting",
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
        self.closed = False  # dropped from the table (deleted, evicted, drained): its background work stops
        self.bg = None  # the worker's background job on this session (rnrdp_server.worker), if any
        self.epoch = 0  # bumped when the state is replaced from outside the worker (reset)
        self.waiting: collections.deque = collections.deque()  # acts behind the one in flight (--acts-in-flight)

    def summary(self) -> dict:
        return session_summary(self)


class SessionTable:
    """Every session of a server, behind one lock (:attr:`lock`; callers of the methods
    marked "caller holds the lock" take it around a whole operation, so a check and its
    change are atomic)."""

    def __init__(self, cfg: "ServeConfig", metrics: "Metrics", model_names: list[str]):
        self.cfg = cfg
        self.lock = threading.Lock()
        self._sessions: dict[str, Session] = {}  # by table_key(id, owner)
        self.by_key = self._sessions  # the same dict, read under the lock by the engine's per-act path
        self._tombstones: collections.OrderedDict[str, tuple[str, float]] = collections.OrderedDict()
        self._owned: collections.Counter[str | None] = collections.Counter()  # sessions per owner
        self._g_sessions = {n: metrics.child(metrics.sessions, n) for n in model_names}
        self._c_evicted = {n: metrics.child(metrics.evicted, n) for n in model_names}
        self._janitor_stop = threading.Event()
        self._janitor = threading.Thread(target=self._janitor_loop, name="rnrdp-janitor", daemon=True)
        self.churn = 0  # sessions created + dropped (for the allocator trim)

    def __len__(self) -> int:
        return len(self._sessions)

    def __iter__(self) -> Iterator[Session]:
        return iter(self._sessions.values())

    def get(self, key: str) -> Session | None:
        return self._sessions.get(key)

    def __getitem__(self, key: str) -> Session:
        return self._sessions[key]

    def __contains__(self, key: str) -> bool:
        return key in self._sessions

    def evicted(self, key: str) -> bool:
        return key in self._tombstones

    # -- caller holds the lock -------------------------------------------------------------
    def lookup(self, sid: str, owner: str | None, replica_id: str) -> Session:
        """Another owner's session is looked up under another key: it is unknown here,
        exactly like an id never created."""
        key = table_key(sid, owner)
        s = self._sessions.get(key)
        if s is not None:
            return s
        if key in self._tombstones:
            model, _ = self._tombstones[key]
            raise ApiError(
                "session_evicted",
                f"session {sid!r} (model {model}) was evicted after being idle more than {self.cfg.session_ttl_s:g} s; "
                "create it again",
            )
        home = replica_of(sid)  # (not the API key owner: the replica the id names)
        where = ""
        if home not in (None, replica_id):  # a proxy sent it to the wrong replica (deploy/README.md)
            where = f"; its id names replica {home!r}, this is {replica_id!r}: route /session/{home}.* there"
        raise ApiError(
            "unknown_session",
            f"no session {sid!r} on this server (never created, deleted, or the server restarted){where}",
        )

    def add(self, sid: str, runner: "ModelRunner", seed: int, owner: str | None) -> Session:
        """A new session, within the server's and the owner's quota."""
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
        self.churn += 1
        self._sessions[s.key] = s
        self._owned[owner] += 1
        self._tombstones.pop(s.key, None)
        self._g_sessions[runner.name].inc()
        return s

    def drop(self, s: Session) -> None:
        s.closed = True
        if self._sessions.pop(s.key, None) is not None:
            self.churn += 1
            self._owned[s.owner] -= 1
            if not self._owned[s.owner]:
                del self._owned[s.owner]
            self._g_sessions[s.runner.name].dec()

    # -- eviction --------------------------------------------------------------------------
    def evict_idle(self) -> int:
        """Drop every session idle longer than ``session_ttl_s`` (a tombstone each)."""
        ttl = self.cfg.session_ttl_s
        now = time.monotonic()
        n = 0
        with self.lock:
            victims = [s for s in self._sessions.values() if not s.busy and now - s.last_used > ttl]
            for s in victims:
                self.drop(s)
                self._tombstones[s.key] = (s.runner.name, time.time())
                self._c_evicted[s.runner.name].inc()
                n += 1
            while len(self._tombstones) > self.cfg.max_tombstones:
                self._tombstones.popitem(last=False)
        if n:
            log.info("evicted %d idle session(s)", n)
        return n

    def start_janitor(self) -> None:
        self._janitor.start()

    def stop_janitor(self) -> None:
        self._janitor_stop.set()

    def _janitor_loop(self, trim: Callable[[], None] | None = None) -> None:
        trim = trim or malloc_trim
        ttl = self.cfg.session_ttl_s
        period = min(max(ttl / 4.0, 0.02), 1.0)
        last_trim, seen = time.monotonic(), self.churn
        while not self._janitor_stop.wait(period):
            self.evict_idle()
            now = time.monotonic()
            if self.churn != seen and now - last_trim >= TRIM_EVERY_S:
                # sessions came or went: hand the allocator's freed pages back to the OS, so
                # RSS follows the live session state instead of the batch temporaries' high tide
                seen, last_trim = self.churn, now
                trim()


_trim_fn: Any = None


def malloc_trim() -> None:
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
