"""This server as one replica among several: its id, its Zenoh offer and replica-addressed
keys, and the HTTP header that names it (vocabulary in :mod:`rnrdp_client.replicas`).

A session lives on the replica that created it.  Over Zenoh every replica answers
``<p>/<model>/offer`` with its load, and only this one declares
``<p>/<model>/r/<id>/session/**``, so requests addressed there reach it alone.  Over
HTTP the session ids this server names start with its id (``<id>.<hex>``), which a
proxy routes on, and every response carries ``X-Rnrdp-Replica``.
"""

from __future__ import annotations

import os
import secrets
import socket

from rnrdp_client.replicas import key_adopt, key_locate, key_offer, key_replica_sessions, valid_replica_id

HEADER = b"x-rnrdp-replica"
# With API keys, a hand-off (``adopt``) needs the key of this name; a draining replica
# presents the key in this environment variable.
REPLICA_KEY_NAME = "replica"
REPLICA_KEY_ENV = "RNRDP_REPLICA_KEY"


def default_replica_id() -> str:
    """``<host>-<pid>-<4 hex>``: unique per process (the random part tells apart two
    processes that reuse a pid, e.g. in containers); the host name is cut to the safe set."""
    host = "".join(c if c.isalnum() or c in "_-" else "-" for c in socket.gethostname())[:40].strip("-") or "rnrdp"
    return f"{host}-{os.getpid()}-{secrets.token_hex(2)}"


def check_replica_id(value: str) -> str:
    if not valid_replica_id(value):
        raise ValueError(f"--replica-id {value!r} must match [A-Za-z0-9_-]{{1,64}} (no dot: it ends the prefix of the session ids)")
    return value


def offer(engine, model: str) -> dict:
    """This replica's answer to ``<p>/<model>/offer``: whether and how loaded."""
    h = engine.health()
    return {
        "replica_id": engine.replica_id,
        "model": model,
        "sessions": h["sessions"],
        "busy_sessions": h["busy_sessions"],
        "max_sessions": h["max_sessions"],
        "status": h["status"],
    }


def declare_zenoh(frontend) -> None:
    """The replica queryables of a :class:`~rnrdp_server.zenoh_transport.ZenohFrontend`:
    per model one offer, one replica-addressed session tree, the hand-off (``adopt``) and
    ``locate``."""
    p, s, engine = frontend.prefix, frontend.session, frontend.engine
    rid = engine.replica_id
    for name in engine.runners:
        frontend._queryables.append(s.declare_queryable(key_offer(name, p), frontend._static(lambda n=name: offer(engine, n), "offer")))
        base = key_replica_sessions(name, rid, p)[: -len("**")]
        frontend._queryables.append(s.declare_queryable(key_replica_sessions(name, rid, p), frontend._session_cb(name, base)))
        frontend._queryables.append(s.declare_queryable(key_adopt(name, rid, p), frontend._adopt_cb(name)))
        frontend._queryables.append(s.declare_queryable(key_locate(name, "*", p), frontend._locate_cb(name)))


class ReplicaHeader:
    """ASGI wrapper: every HTTP response names the replica that sent it."""

    def __init__(self, app, replica_id: str):
        self.app = app
        self._header = (HEADER, replica_id.encode())

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_named(msg):
            if msg["type"] == "http.response.start":
                msg = {**msg, "headers": [*msg.get("headers", ()), self._header]}
            await send(msg)

        await self.app(scope, receive, send_named)
