"""Replicas: several ``rnrdp-serve`` processes serving the same models, each session
living on exactly one of them.

Every server has a *replica id* (``rnrdp-serve --replica-id``, default
``<host>-<pid>-<random>``), ``[A-Za-z0-9_-]``, at most 64 characters: no dot.

Session ids a server names itself are *pinned*: ``<replica id>.<32 hex digits>``.  The
replica that holds such a session is the text before its first dot, so a proxy can
route HTTP requests by the id in the path (``deploy/README.md``)::

    /session/gpu1.3f2a...e9/act  ->  replica gpu1

Zenoh keys (``<p>`` is the prefix) next to the unaddressed ones of
:mod:`rnrdp_client.protocol`:

=============================================  ==============================================
``<p>/<model>/offer``                          every replica of the model answers with its load
``<p>/<model>/r/<replica>/session/create``     create on that replica only
``<p>/<model>/r/<replica>/session/<id>/<op>``  act / reset / get / delete there only
``<p>/<model>/r/<replica>/adopt``              hand a session's state to that replica
``<p>/<model>/locate/<id>``                    answered only by the replica holding the session
=============================================  ==============================================

A client asks ``offer``, creates on the replica with the fewest sessions and addresses
every later request of the session to that replica's keys, which no other replica
declares: a second replica never answers them, not even with a 404, so one joining
mid-session cannot make the client see ``SessionLost``.

A replica that drains (``rnrdp-serve --state-dir``, SIGTERM) hands each session to
another replica (``adopt``); until it exits it answers the session's requests with 503
``session_moved`` naming the new holder (``moved_to``), and after that ``locate`` finds
it.  So a client follows its session to the new replica without creating it again.
"""

from __future__ import annotations

import random
import string
import uuid

from rnrdp_client.protocol import DEFAULT_PREFIX

REPLICA_PATTERN = r"^[A-Za-z0-9_\-]{1,64}$"
_REPLICA_CHARS = string.ascii_letters + string.digits + "_-"
_HEX = "0123456789abcdef"


def valid_replica_id(s: object) -> bool:
    """Whether ``s`` matches :data:`REPLICA_PATTERN` (no dot: it ends a pinned id's prefix)."""
    return isinstance(s, str) and 0 < len(s) <= 64 and not s.strip(_REPLICA_CHARS)


def pinned_session_id(replica: str) -> str:
    """A fresh session id pinned to ``replica``: ``<replica>.<32 hex>``."""
    return f"{replica}.{uuid.uuid4().hex}"


def replica_of(session_id: str) -> str | None:
    """The replica a pinned session id names, ``None`` for any other id."""
    head, dot, tail = session_id.partition(".")
    if dot and len(tail) == 32 and not tail.strip(_HEX) and valid_replica_id(head):
        return head
    return None


def key_offer(model: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/{model}/offer"


def key_replica_sessions(model: str, replica: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The key expression one replica declares for its sessions of ``model``."""
    return f"{prefix}/{model}/r/{replica}/session/**"


def key_replica_create(model: str, replica: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/{model}/r/{replica}/session/create"


def key_replica_session(model: str, replica: str, session_id: str, op: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``op`` is one of ``act``, ``reset``, ``get``, ``delete``."""
    return f"{prefix}/{model}/r/{replica}/session/{session_id}/{op}"


def key_adopt(model: str, replica: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/{model}/r/{replica}/adopt"


def key_locate(model: str, session_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/{model}/locate/{session_id}"


def pick_replica(offers: list[dict], rng: random.Random | None = None) -> dict | None:
    """The offer of the replica to create on: fewest sessions, then fewest busy ones, ties
    at random (so clients that start together spread out); a full replica only when every
    one is; ``None`` without offers."""
    # a draining replica takes no new sessions
    valid = [o for o in offers if valid_replica_id(o.get("replica_id")) and o.get("status", "ok") == "ok"]
    # a full replica only when all are: its 429 then says so
    usable = [o for o in valid if o.get("sessions", 0) < o.get("max_sessions", 1 << 62)] or valid
    if not usable:
        return None
    best = min((o.get("sessions", 0), o.get("busy_sessions", 0)) for o in usable)
    tied = [o for o in usable if (o.get("sessions", 0), o.get("busy_sessions", 0)) == best]
    return (rng or random).choice(tied)


def merge_models(replies: list[dict]) -> list[dict]:
    """Model entries of several ``/models`` replies (one per replica), one per name in the
    order first seen, each with ``replicas``: the ids of every replica that serves it."""
    out: dict[str, dict] = {}
    for reply in replies:
        rid = reply.get("replica_id") if isinstance(reply, dict) else None
        for m in (reply.get("models") or []) if isinstance(reply, dict) else []:
            if not isinstance(m, dict):
                continue
            entry = out.setdefault(m.get("name"), {**m, "replicas": []})
            r = m.get("replica_id", rid)
            if r is not None and r not in entry["replicas"]:
                entry["replicas"].append(r)
    return list(out.values())
