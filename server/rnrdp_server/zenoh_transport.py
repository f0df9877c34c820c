"""The Zenoh transport: the session API as queryables (key expressions in
:mod:`rnrdp_client.protocol`).

Query payloads and replies are the msgpack messages of the HTTP API; a refusal is sent
with ``query.reply_err`` carrying the error body.  Queryable callbacks decode and hand
the request to the engine.  A lone session's one-NFE act runs right on the callback's
thread (the engine's inline path: no hand-off to the worker and back), so that thread is
held for at most one forward; laddering, Diffusion Policy re-plans and batches go to the
model worker, which replies when the action is ready.

With API keys (:mod:`rnrdp_server.auth`) every queryable but health wants the key in the
query's attachment; a session belongs to the key that made it.  A payload is measured
against ``--max-body-bytes`` before any of it is copied or decoded.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import queue
import threading
import time
from typing import Any, Iterable

import zenoh

from rnrdp_client import wire
from rnrdp_client.protocol import ATTACHMENT_KEY, DEFAULT_PREFIX, error_body
from rnrdp_client.replicas import key_adopt, key_offer
from rnrdp_server.auth import KeyRing, attachment_key
from rnrdp_server.engine import Engine
from rnrdp_server.errors import ApiError, body_error
from rnrdp_server.replica import REPLICA_KEY_ENV, REPLICA_KEY_NAME, declare_zenoh

log = logging.getLogger("rnrdp_server.zenoh")

BATCH_REPLY_INLINE = 2  # replies of forwards with more sessions go through the replier thread
SESSION_OPS = ("act", "reset", "get", "delete")  # <p>/<model>/session/<id>/<op>
ROUTES_MAX = 4096  # key expressions a session tree remembers the parse of (Routes)


def make_config(
    mode: str = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    multicast_scouting: bool = True,
    config_file: str | None = None,
) -> "zenoh.Config":
    """A Zenoh config: ``mode`` peer|client|router, explicit endpoints, multicast scouting."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    connect, listen = list(connect), list(listen)
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    return conf


class ZenohFrontend:
    def __init__(self, engine: Engine, conf: "zenoh.Config", prefix: str = DEFAULT_PREFIX, keys: KeyRing | None = None):
        self.engine = engine
        self.keys = keys or KeyRing()
        self.limit = engine.cfg.max_body_bytes
        self.conf = conf
        self.prefix = prefix.strip("/")
        self.session = None
        self._queryables: list = []
        self._metrics = engine.metrics
        # Replies of a batch go through this thread so the model worker can start its next
        # forward at once; a lone reply is sent inline (one thread hop less).
        self._replies: queue.SimpleQueue = queue.SimpleQueue()
        self._replier = threading.Thread(target=self._reply_loop, name="rnrdp-zenoh-replier", daemon=True)
        self._offers_cache: tuple[str, float, list[dict]] | None = None  # a drain asks the offers once

    def start(self) -> None:
        self._replier.start()
        self.session = zenoh.open(self.conf)
        p, s = self.prefix, self.session
        self._queryables.append(s.declare_queryable(f"{p}/models", self._static(lambda: self.engine.models(), "models")))
        self._queryables.append(s.declare_queryable(f"{p}/healthz", self._static(self.engine.health, "healthz", open_=True)))
        for name in self.engine.runners:
            self._queryables.append(
                s.declare_queryable(f"{p}/{name}/metadata", self._static(lambda n=name: self.engine.model(n), "model"))
            )
            self._queryables.append(s.declare_queryable(f"{p}/{name}/session/**", self._session_cb(name)))
        declare_zenoh(self)
        log.info("zenoh queryables declared under %s/ (replica %s)", p, self.engine.replica_id)

    def stop(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._queryables.clear()
        self._replies.put(None)
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass
            self.session = None

    # -- replies ----------------------------------------------------------------------------
    def _reply_loop(self) -> None:
        while True:
            item = self._replies.get()
            if item is None:
                return
            self._answer_now(*item)

    def _answer(self, query, op: str, t0: float, status: int, body: dict) -> None:
        """Reply ``body`` to ``query`` (``t0``: when it came); ``functools.partial(self._answer,
        query, op, t0)`` is the engine's ``done``."""
        timing = body.get("timing")
        if isinstance(timing, dict) and timing.get("batch", 0) > BATCH_REPLY_INLINE:
            self._replies.put((query, op, t0, status, body))
        else:
            self._answer_now(query, op, t0, status, body)
            # The reply is queued for Zenoh's sender thread: give it the core before this
            # thread goes on with its bookkeeping (on a small machine they share one).
            os.sched_yield()

    def _answer_now(self, query, op: str, t0: float, status: int, body: dict) -> None:
        t1 = time.perf_counter()
        timing = body.get("timing") if status < 400 else None
        if isinstance(timing, dict):
            timing["server_ms"] = (t1 - t0) * 1e3
        if status >= 400:  # Zenoh has no headers: the error body names the replica
            body = {**body, "replica_id": self.engine.replica_id}
        try:
            try:
                data = wire.encode(body)
            except wire.WireError as e:
                status, body = 500, error_body("internal_error", f"reply encoding failed: {e}")
                data = wire.encode(body)
            if status < 400:
                query.reply(query.key_expr, data)
            else:
                query.reply_err(data)
        except Exception:  # noqa: BLE001 - the querier may be gone
            log.debug("zenoh reply failed", exc_info=True)
        finally:
            try:
                query.drop()
            except Exception:  # noqa: BLE001
                pass
        self._metrics.observe_request("zenoh", op, status, t1 - t0)

    def _owner(self, query) -> str | None:
        """The API key name of ``query`` (``None`` on an open server); ApiError 401."""
        if not self.keys.enabled:
            return None
        att = query.attachment
        return self.keys.owner(attachment_key(att.to_bytes() if att is not None else None))

    def _payload(self, query) -> bytes:
        """The query's payload, refused (413) before it is copied when over the limit."""
        payload = query.payload
        if payload is None:
            return b""
        n = len(payload)
        if n > self.limit:
            raise ApiError("body_too_large", f"payload of {n} bytes exceeds the limit of {self.limit} bytes (--max-body-bytes)")
        return payload.to_bytes()

    def _static(self, fn, op: str, open_: bool = False):
        def cb(query) -> None:
            t0 = time.perf_counter()
            try:
                if not open_:
                    self._owner(query)
                status, body = 200, fn()
            except ApiError as e:
                status, body = e.status, e.body()
            except Exception as e:  # noqa: BLE001
                log.exception("zenoh %s failed", op)
                status, body = 500, error_body("internal_error", f"{type(e).__name__}: {e}")
            self._answer(query, op, t0, status, body)

        return cb

    def _session_cb(self, model: str, base: str | None = None):
        """The callback of a session key tree: ``base`` + ``create`` or ``<id>/<op>``
        (default: the unaddressed ``<p>/<model>/session/``)."""
        routes = Routes(base or f"{self.prefix}/{model}/session/")
        engine, auth, answer = self.engine, self.keys.enabled, self._answer

        def cb(query) -> None:
            t0 = time.perf_counter()
            op = "session"
            try:
                owner = self._owner(query) if auth else None  # before the payload is looked at
                route = routes.of(str(query.key_expr))
                data = self._payload(query)
                try:
                    msg = wire.decode(data) if data else None
                except wire.WireError as e:
                    raise body_error(e) from None
                if type(route) is not tuple:  # after the payload: a bad body is refused first, as it always was
                    raise route
                op, sid = route
                done = functools.partial(answer, query, op, t0)
                if op == "act":  # the engine refuses a session of another model than the key's
                    engine.act(sid, {} if msg is None else msg, done, inline=True, owner=owner, model=model)
                elif op == "create":
                    engine.create(_with_model(msg, model), done, owner=owner)
                else:
                    self._check_model(sid, model, owner)  # the session must belong to the key's model
                    if op == "reset":
                        engine.reset(sid, msg, done, owner=owner)
                    else:
                        done(200, (engine.get if op == "get" else engine.delete)(sid, owner))
            except ApiError as e:
                answer(query, op, t0, e.status, e.body())
            except Exception as e:  # noqa: BLE001
                log.exception("zenoh %s failed", op)
                answer(query, op, t0, 500, error_body("internal_error", f"{type(e).__name__}: {e}"))

        return cb

    # -- hand-offs between replicas -------------------------------------------------------------
    def _adopt_cb(self, model: str):
        """``<p>/<model>/r/<this replica>/adopt``: take the session of the state record in
        the payload.  With API keys only the key named :data:`REPLICA_KEY_NAME` may."""
        def cb(query) -> None:
            t0 = time.perf_counter()
            try:
                if self.keys.enabled and self._owner(query) != REPLICA_KEY_NAME:
                    raise ApiError("unauthorized", f"a hand-off needs the API key named {REPLICA_KEY_NAME!r}")
                data = self._payload(query)
                if not data:
                    raise ApiError("malformed_body", "a hand-off carries a state record; the payload is empty")
                body = self.engine.adopt(data, model)
                status = 200
            except ApiError as e:
                status, body = e.status, e.body()
            except Exception as e:  # noqa: BLE001
                log.exception("zenoh adopt failed")
                status, body = 500, error_body("internal_error", f"{type(e).__name__}: {e}")
            self._answer(query, "adopt", t0, status, body)

        return cb

    def _locate_cb(self, model: str):
        """``<p>/<model>/locate/<id>``: only the replica holding the session answers (the
        others drop the query unanswered, so the asker hears from the holder alone)."""
        base = f"{self.prefix}/{model}/locate/"

        def cb(query) -> None:
            t0 = time.perf_counter()
            try:
                sid = str(query.key_expr)[len(base):]
                owner = self._owner(query)
                if self.engine.holds(sid, owner):
                    self._answer(query, "locate", t0, 200, {"session_id": sid, "replica_id": self.engine.replica_id})
                    return
            except ApiError:
                pass  # not for this asker: no answer at all
            except Exception:  # noqa: BLE001
                log.exception("zenoh locate failed")
            try:
                query.drop()
            except Exception:  # noqa: BLE001
                pass

        return cb

    def handoff(self, model: str, record: bytes) -> str | None:
        """Hand the session of ``record`` to the least loaded other replica of ``model``
        that takes it: that replica's id, or ``None`` when none does."""
        att = os.environ.get(REPLICA_KEY_ENV)
        attachment = wire.encode({ATTACHMENT_KEY: att}) if att else None
        offers = self._handoff_offers(model, attachment)
        for o in sorted(offers, key=lambda o: (o.get("sessions", 0), o.get("busy_sessions", 0))):
            rid = o["replica_id"]
            try:
                replies = list(self.session.get(key_adopt(model, rid, self.prefix), payload=record, timeout=5.0,
                                                attachment=attachment))
            except Exception:  # noqa: BLE001
                log.debug("hand-off query to %s failed", rid, exc_info=True)
                continue
            for r in replies:
                if r.ok is not None:
                    o["sessions"] = o.get("sessions", 0) + 1
                    return rid
                log.warning("replica %s refused a hand-off: %s", rid, r.err.payload.to_bytes()[:300].decode("utf-8", "replace"))
        return None

    def _handoff_offers(self, model: str, attachment) -> list[dict]:
        """The other replicas of ``model`` that take sessions now, asked once per drain
        (three tries a moment apart when none answers: a busy replica's reply may be late)."""
        cache = self._offers_cache
        if cache is not None and cache[0] == model and time.monotonic() - cache[1] < 5.0:
            return cache[2]
        seen: list = []
        out: list[dict] = []
        for attempt in range(3):
            seen = []
            try:
                for r in self.session.get(key_offer(model, self.prefix), timeout=2.0, attachment=attachment,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                    if r.ok is None:
                        seen.append("error reply")
                        continue
                    try:
                        o = wire.decode(r.ok.payload.to_bytes())
                    except wire.WireError:
                        seen.append("undecodable reply")
                        continue
                    seen.append((o.get("replica_id"), o.get("status")) if isinstance(o, dict) else type(o).__name__)
                    if isinstance(o, dict) and o.get("status") == "ok" and o.get("replica_id") not in (None, self.engine.replica_id):
                        out.append(o)
            except Exception as e:  # noqa: BLE001
                seen.append(f"{type(e).__name__}: {e}")
            if out:
                break
            time.sleep(0.2 * (attempt + 1))
        if not out:
            log.warning("no other replica of %s takes sessions (offers: %s)", model, seen or "none")
        self._offers_cache = (model, time.monotonic(), out)
        return out

    def _check_model(self, sid: str, model: str, owner: str | None) -> None:
        info = self.engine.get(sid, owner)  # raises unknown / evicted / invalid id
        if info["model"] != model:
            raise ApiError("session_conflict", f"session {sid!r} belongs to model {info['model']!r}, not {model!r}")


class Routes:
    """The operations of one session key tree, each key expression parsed once: a session
    sends all its acts on one key, so an act costs a dict lookup.  At most ``limit`` keys
    are remembered (then it starts over); keys that name no operation are not.

    :meth:`of` gives ``(op, session id)`` (``("create", "")`` for ``<base>create``), or the
    ApiError 404 that refuses the key, for the caller to raise once the payload is checked."""

    def __init__(self, base: str, limit: int = ROUTES_MAX):
        self.base = base
        self.limit = limit
        self._known: dict[str, tuple[str, str]] = {}

    def __len__(self) -> int:
        return len(self._known)

    def of(self, key: str) -> "tuple[str, str] | ApiError":
        route = self._known.get(key)
        if route is not None:
            return route
        route = self.parse(key)
        if type(route) is tuple:
            if len(self._known) >= self.limit:
                self._known.clear()  # (one C call, safe beside other threads' lookups)
            self._known[key] = route
        return route

    def parse(self, key: str) -> "tuple[str, str] | ApiError":
        base = self.base
        parts = (key[len(base):] if key.startswith(base) else "").split("/")
        if parts == ["create"]:
            return "create", ""
        if len(parts) != 2:
            return ApiError("not_found", f"no operation at key {key!r}; expected {base}<id>/(act|reset|get|delete)")
        sid, op = parts
        if op not in SESSION_OPS:
            return ApiError("not_found", f"unknown operation {op!r}; expected act, reset, get or delete")
        return op, sid


def _with_model(msg: Any, model: str) -> Any:
    """The key names the model; a payload may repeat it but not contradict it."""
    if msg is None:
        return {"model": model}
    if isinstance(msg, dict):
        given = msg.get("model")
        if given is not None and given != model:
            raise ApiError("invalid_request", f"payload names model {given!r} but the key names {model!r}")
        msg["model"] = model  # the freshly decoded message is ours: no copy
    return msg
