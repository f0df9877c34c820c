"""``ZenohTransport``: the client's requests as queries to the server's queryables.

Key expressions are in :mod:`rnrdp_client.protocol` and :mod:`rnrdp_client.replicas`.
A session is placed on one replica (the one with the fewest sessions) when it is
created, and every later query of it goes to that replica's keys alone.
"""

from __future__ import annotations

import json
import time
from typing import Any

from rnrdp_client import wire
from rnrdp_client.errors import RnrdpError, ServerReplyError, ServerUnavailable, from_reply
from rnrdp_client.options import ZenohOptions
from rnrdp_client.polling import Poll, check_wait, polled_replies
from rnrdp_client.protocol import ATTACHMENT_KEY, key_create, key_healthz, key_models, key_session
from rnrdp_client.replicas import (
    key_locate,
    key_offer,
    key_replica_create,
    key_replica_session,
    merge_models,
    pick_replica,
    valid_replica_id,
)

__all__ = ["ZenohTransport", "ZENOH_RECONNECT"]

ZENOH_RECONNECT = {"period_init_ms": 250, "period_max_ms": 250, "period_increase_factor": 1.0}


def _zenoh_refusal(err, url: str) -> ServerReplyError | None:
    """The error of a Zenoh error reply carrying the server's error body, else ``None``."""
    data = err.payload.to_bytes() if err is not None else b""
    try:
        body = wire.decode(data) if data else None
    except wire.WireError:
        body = None
    e = body.get("error") if isinstance(body, dict) else None
    if isinstance(e, dict):
        return from_reply(int(e.get("status", 500)), e.get("code"), str(e.get("message", "")), url, e.get("moved_to"))
    return None


def zenoh_config(zenoh, options: ZenohOptions):
    """The ``zenoh.Config`` that ``options`` describe (``zenoh``: the imported module)."""
    conf = zenoh.Config.from_file(options.config_file) if options.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(options.mode))
    if options.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(options.multicast_scouting))
    if options.connect and options.config_file is None:
        # a lost link to the endpoint is retried every 250 ms (Zenoh's default backs off
        # from 1 s to 4 s: after a server restart the client would lose seconds more)
        conf.insert_json5("connect/retry", json.dumps(ZENOH_RECONNECT))
    return conf


class ZenohTransport:
    """Queries to the server's queryables; implements :class:`~rnrdp_client.transport.Transport`.

    ``replica`` is the replica holding this transport's session once it is placed
    (``None`` before, and when no replica answers offers: a server older than replicas,
    reached through the unaddressed keys).
    """

    GATHER_SETTLE_S = 0.3  # gather=True: a replica set unchanged this long after the first answer is complete

    def __init__(self, options: ZenohOptions, timeout_s: float, wait: str = "auto", api_key: str | None = None):
        import zenoh

        self._zenoh = zenoh
        self.options = options
        self.wait = check_wait(wait)
        self.timeout_s = timeout_s
        self.prefix = options.prefix.strip("/")
        self.url = "zenoh:" + ",".join(options.connect) if options.connect else "zenoh"
        conf = zenoh_config(zenoh, options)
        try:
            self.session = zenoh.open(conf)
        except Exception as e:  # noqa: BLE001 - zenoh raises its own error type
            raise ServerUnavailable(self.url, f"cannot open a Zenoh session: {e}") from None
        self._attachment = wire.encode({ATTACHMENT_KEY: api_key}) if api_key is not None else None
        self._queriers: dict[str, Any] = {}
        self.replica: str | None = None
        # Zenoh's default consolidation holds replies until the query is finalised; we take
        # the first reply, so let it through as soon as it arrives.
        self._no_consolidation = zenoh.ConsolidationMode.NONE

    def _first_reply(self, replies, key: str, t0: float | None = None) -> Any:
        for r in replies:
            ok = r.ok
            if ok is not None:
                try:
                    return wire.decode(ok.payload.to_bytes())
                except wire.WireError as e:
                    raise RnrdpError(f"{self.url} {key}: undecodable reply: {e}") from None
            err = _zenoh_refusal(r.err, self.url)
            if err is not None:
                raise err
            data = r.err.payload.to_bytes() if r.err is not None else b""
            raise ServerUnavailable(self.url, f"{key}: {data[:200].decode('utf-8', 'replace') or 'query failed'}")
        waited = time.perf_counter() - t0 if t0 is not None else self.timeout_s
        if waited < 0.9 * self.timeout_s:  # the query ended early: nothing serves the key (say so, not "within 10 s")
            raise ServerUnavailable(
                self.url, f"no rnrdp server answered {key!r}: the query ended after {waited:.2f} s with no reply, "
                "so nothing on this Zenoh network serves that key now"
            )
        raise ServerUnavailable(self.url, f"no reply within {self.timeout_s:g} s to {key!r}")

    def query(self, key: str, msg: Any = None, cache: bool = False) -> Any:
        """The decoded first reply to a query of ``key`` with payload ``msg``; ``cache``
        keeps a querier for the key (the act keys, asked every control step)."""
        payload = wire.encode(msg) if msg is not None else None
        t0 = time.perf_counter()
        try:
            if cache:
                q = self._queriers.get(key)
                if q is None:
                    if len(self._queriers) > 64:
                        self._close_queriers()
                    q = self._queriers[key] = self.session.declare_querier(
                        key, timeout=self.timeout_s, consolidation=self._no_consolidation
                    )
                replies = q.get(payload=payload, attachment=self._attachment)
            else:
                replies = self.session.get(
                    key, payload=payload, timeout=self.timeout_s, consolidation=self._no_consolidation, attachment=self._attachment
                )
        except Exception as e:  # noqa: BLE001
            raise ServerUnavailable(self.url, f"{key}: {e}") from None
        if self.wait == "block":
            return self._first_reply(replies, key, t0)
        with Poll(self.wait, self.timeout_s + 1.0) as poll:  # the query's own timeout ends a "spin" wait
            return self._first_reply(polled_replies(replies, self._zenoh.ZError, poll.seconds), key, t0)

    def _close_queriers(self) -> None:
        for q in self._queriers.values():
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._queriers.clear()

    def _all_replies(self, key: str, timeout_s: float) -> list[dict]:
        """The decoded ok replies of every queryable that answers ``key``.  None, but a
        refusal with the server's error body (e.g. 401 for a missing API key): that error,
        at once (waiting would not change it)."""
        out, refusal = [], None
        for r in self.session.get(key, timeout=timeout_s, consolidation=self._no_consolidation, attachment=self._attachment):
            if r.ok is not None:
                try:
                    body = wire.decode(r.ok.payload.to_bytes())
                except wire.WireError:
                    continue
                if isinstance(body, dict):
                    out.append(body)
            elif refusal is None:
                refusal = _zenoh_refusal(r.err, self.url)
        if not out and refusal is not None:
            raise refusal
        return out

    # -- the Transport protocol ----------------------------------------------------------
    def models(self, gather: bool = False) -> list[dict]:
        """The models of every answering server; waits (up to the timeout) until one answers.
        With ``gather`` it then keeps asking until no new replica has answered for
        ``GATHER_SETTLE_S``, so replicas whose routes are still being discovered are included."""
        key = key_models(self.prefix)
        deadline = time.monotonic() + self.timeout_s
        delay = 0.02
        replies: dict[Any, dict] = {}
        t_new = 0.0
        while True:
            for body in self._all_replies(key, min(self.timeout_s, 2.0)):
                rid = body.get("replica_id", id(body))
                if rid not in replies:
                    replies[rid] = body
                    t_new = time.monotonic()
            now = time.monotonic()
            if replies:
                if not gather or now - t_new >= self.GATHER_SETTLE_S or now + delay > deadline:
                    return merge_models(list(replies.values()))
            elif now + delay > deadline:
                raise ServerUnavailable(self.url, f"no rnrdp server answered {key!r} within {self.timeout_s:g} s")
            time.sleep(delay)
            delay = min(delay * 2, 0.1 if replies else 0.5)

    def offers(self, model: str) -> list[dict]:
        """Every replica's offer for a new session of ``model`` (its load)."""
        try:
            return self._all_replies(key_offer(model, self.prefix), min(self.timeout_s, 2.0))
        except RnrdpError:  # the replicas' own refusal (401): as it is
            raise
        except Exception as e:  # noqa: BLE001 - zenoh raises its own error type
            raise ServerUnavailable(self.url, f"{key_offer(model, self.prefix)}: {e}") from None

    def place(self, model: str) -> str | None:
        """The replica this session lives on, chosen now if not yet (fewest sessions);
        ``None`` when no replica answers offers (a server older than replicas: the
        unaddressed keys are used)."""
        if self.replica is None:
            best = pick_replica(self.offers(model))
            self.replica = best["replica_id"] if best is not None else None
        return self.replica

    def locate(self, model: str, sid: str) -> str | None:
        """The replica that holds session ``sid`` now (only it answers), ``None`` if none does."""
        try:
            for body in self._all_replies(key_locate(model, sid, self.prefix), min(self.timeout_s, 2.0)):
                rid = body.get("replica_id")
                if body.get("session_id") == sid and valid_replica_id(rid):
                    return rid
        except RnrdpError:
            return None
        except Exception:  # noqa: BLE001 - zenoh raises its own error type
            return None
        return None

    def _skey(self, model: str, sid: str, op: str) -> str:
        if self.replica is not None:
            return key_replica_session(model, self.replica, sid, op, self.prefix)
        return key_session(model, sid, op, self.prefix)

    def health(self) -> dict:
        return self.query(key_healthz(self.prefix))

    def act(self, model: str, sid: str, msg: dict) -> dict:
        return self.query(self._skey(model, sid, "act"), msg, cache=True)

    def create(self, model: str, msg: dict) -> dict:
        rid = self.place(model)
        return self.query(key_replica_create(model, rid, self.prefix) if rid else key_create(model, self.prefix), msg)

    def reset(self, model: str, sid: str, msg: dict) -> dict:
        return self.query(self._skey(model, sid, "reset"), msg)

    def get(self, model: str, sid: str) -> dict:
        return self.query(self._skey(model, sid, "get"))

    def delete(self, model: str, sid: str) -> dict:
        return self.query(self._skey(model, sid, "delete"))

    def close(self) -> None:
        self._close_queriers()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
