"""``PolicyClient``: one control session on an rnrdp policy server, over HTTP or Zenoh.

Needs numpy and msgpack (plus zenoh for Zenoh servers) -- never torch.  HTTP goes over
one kept-alive connection with the lean HTTP/1.1 of :mod:`rnrdp_client.http11` (about
0.13 ms less per request than ``http.client``, which is used for https only).

::

    from rnrdp_client import PolicyClient
    with PolicyClient("http://127.0.0.1:8000", model="relocate-rnrdp", seed=0) as pc:
        pc.create(first_obs=obs)          # optional: ladder before the loop starts
        while not done:
            action = pc.act(obs)          # (action_dim,) float32
            print(pc.last_timing)         # rtt_ms, queue_ms, compute_ms, nfe, step, ...
        pc.reset()                        # next episode

Server strings: ``http://HOST:PORT`` (or https), ``zenoh`` (Zenoh defaults: peer mode,
multicast scouting) and ``zenoh:ENDPOINT[,ENDPOINT...]`` (connect there, scouting off),
e.g. ``zenoh:tcp/127.0.0.1:7447``; ``zenoh_mode="client"`` talks through a router.

API keys: ``api_key=`` (default: the ``RNRDP_API_KEY`` environment variable) is sent with
every request, as ``Authorization: Bearer KEY`` over HTTP and in the query attachment
over Zenoh; a server with ``--api-keys`` refuses requests without a known one
(:class:`~rnrdp_client.errors.Unauthorized`).

``wait`` says how the calling thread waits for a reply:

* ``"auto"`` (the default) polls for the first 50 ms of a call (``AUTO_SPIN_S``), then
  sleeps in the kernel.  At most one call per spare core polls at once (a process on
  ``n`` usable cores lets ``n - 1`` calls poll; the others, and every call on one
  core, sleep at once).
* ``"spin"`` polls for the whole call, whatever else the process does.
* ``"block"`` always sleeps in the kernel.

Polling yields the core to any other runnable thread between polls.  It keeps the CPU
awake, so the reply is seen a wake-up sooner (0.1-0.2 ms on a virtual machine, where
waking an idle vCPU is slow) at the price of a busy core while the call lasts: with
RNR-DP that is the server's forward time, most of every control period.  Pass
``wait="block"`` where that core is wanted for something else.
"""

from __future__ import annotations

import http.client
import os
import select
import socket
import threading
import time
import uuid
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from rnrdp_client import wire
from rnrdp_client.errors import (
    BadRequest,
    ClientClosed,
    ModelNotFound,
    RnrdpError,
    ServerReplyError,
    ServerUnavailable,
    SessionBusy,
    SessionLost,
    from_reply,
)
from rnrdp_client.http11 import ConnectionClosed, Http11Connection, Response
from rnrdp_client.protocol import ATTACHMENT_KEY, DEFAULT_PREFIX, key_create, key_healthz, key_models, key_session, valid_id
from rnrdp_client.replicas import key_offer, key_replica_create, key_replica_session, merge_models, pick_replica
from rnrdp_client.resilience import Attempts

__all__ = ["PolicyClient", "list_models", "connect", "check_server"]

API_KEY_ENV = "RNRDP_API_KEY"
WAITS = ("auto", "spin", "block")
ZENOH_RECONNECT = {"period_init_ms": 250, "period_max_ms": 250, "period_increase_factor": 1.0}
AUTO_SPIN_S = 0.05  # "auto" polls this long, then sleeps (a DP re-plan may take far longer)


def resolve_api_key(api_key: str | None) -> str | None:
    """``api_key``, else ``$RNRDP_API_KEY`` (set and not empty), else ``None`` (no key sent)."""
    key = api_key if api_key is not None else (os.environ.get(API_KEY_ENV) or None)
    if key is not None and (not key or any(c.isspace() for c in key) or not (key.isascii() and key.isprintable())):
        # (never echo the key)
        raise ValueError("the API key is empty, or has whitespace or characters outside printable ASCII in it")
    return key or None


def _check_wait(wait: str) -> str:
    if wait not in WAITS:
        raise ValueError(f"wait must be one of {WAITS}, got {wait!r}")
    return wait


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# Process-wide: "auto" calls poll only while a core is left for everything else (none on one core).
_SPIN_SLOTS = threading.BoundedSemaphore(usable_cores() - 1) if usable_cores() > 1 else None


class _Poll:
    """How one call waits: ``seconds`` of polling (0: sleep at once), then sleeping.  As
    a context manager it holds an "auto" call's spin slot for the call."""

    __slots__ = ("seconds", "_slot")

    def __init__(self, wait: str, timeout_s: float):
        self._slot = False
        if wait == "spin":
            self.seconds = timeout_s
        elif wait == "auto" and _SPIN_SLOTS is not None and _SPIN_SLOTS.acquire(blocking=False):
            self._slot = True
            self.seconds = min(AUTO_SPIN_S, timeout_s)
        else:
            self.seconds = 0.0

    def __enter__(self) -> "_Poll":
        return self

    def __exit__(self, *exc) -> None:
        if self._slot:
            self._slot = False
            _SPIN_SLOTS.release()


# -- transports ----------------------------------------------------------------------------
def _error_of(status: int, data: bytes, ctype: str | None, url: str) -> ServerReplyError:
    body: Any = None
    try:
        if ctype and "json" in ctype:
            body = wire.decode_json(data)
        elif data:
            body = wire.decode(data)
    except wire.WireError:
        body = None
    err = body.get("error") if isinstance(body, dict) else None
    if isinstance(err, dict):
        return from_reply(int(err.get("status", status)), err.get("code"), str(err.get("message", "")), url)
    text = data[:200].decode("utf-8", "replace") if data else ""
    return from_reply(status, None, f"HTTP {status}: {text}", url)


class _TlsConnection:
    """``http.client`` over TLS behind the interface of :class:`Http11Connection`."""

    def __init__(self, host: str, port: int, timeout_s: float):
        self._c = http.client.HTTPSConnection(host, port, timeout=timeout_s)
        self._c.connect()
        try:
            self._c.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass

    @property
    def sock(self):
        return self._c.sock

    def send(self, method: str, target: str, body: bytes | None, headers: dict[str, str]) -> None:
        self._c.request(method, target, body=body, headers=headers)

    def read_response(self, method: str) -> Response:
        if self._c.sock is None:
            raise ConnectionClosed("the connection is closed")
        r = self._c.getresponse()
        body = r.read()
        return Response(r.status, {k.lower(): v for k, v in r.getheaders()}, body, bool(r.will_close))

    def close(self) -> None:
        try:
            self._c.close()
        except OSError:
            pass


class HttpTransport:
    """Requests over one kept-alive HTTP/1.1 connection (reconnects when it drops)."""

    _HEADERS = {"Content-Type": wire.MSGPACK, "Accept": wire.MSGPACK}

    def __init__(self, url: str, timeout_s: float, wait: str = "auto", api_key: str | None = None):
        u = urlsplit(url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"not an HTTP server URL: {url!r}")
        self.url = url.rstrip("/")
        self.https = u.scheme == "https"
        self.host = u.hostname
        self.port = u.port or (443 if self.https else 80)
        self.base = u.path.rstrip("/")
        self.timeout_s = timeout_s
        # TLS may hold decrypted bytes the socket no longer shows as readable: no polling there
        self.wait = "block" if self.https else _check_wait(wait)
        self._headers = dict(self._HEADERS)
        if api_key is not None:
            self._headers["Authorization"] = f"Bearer {api_key}"
        self._conn: Http11Connection | _TlsConnection | None = None

    def _new_conn(self):
        if not self.https:
            return Http11Connection(self.host, self.port, self.timeout_s)
        return _TlsConnection(self.host, self.port, self.timeout_s)

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def request(self, method: str, path: str, msg: Any = None) -> Any:
        body = wire.encode(msg) if msg is not None else None
        status, data, ctype = self._roundtrip(method, path, body)
        if status >= 400:
            raise _error_of(status, data, ctype, self.url)
        if not data:
            return None
        try:
            return wire.decode_json(data) if ctype and "json" in ctype else wire.decode(data)
        except wire.WireError as e:
            raise RnrdpError(f"{self.url}{path}: undecodable reply: {e}") from None

    def _roundtrip(self, method: str, path: str, body: bytes | None) -> tuple[int, bytes, str | None]:
        for attempt in (0, 1):
            reused = self._conn is not None
            try:
                if self._conn is None:
                    self._conn = self._new_conn()
                conn = self._conn
                try:
                    conn.send(method, self.base + path, body, self._headers)
                except (BrokenPipeError, ConnectionResetError):
                    # the server may have refused the body early (413) and closed: read its reply
                    early = self._early_reply(conn, method)
                    if early is None:
                        raise
                    return early
                if self.wait != "block":
                    with _Poll(self.wait, self.timeout_s) as poll:
                        if poll.seconds and not _poll_readable(conn.sock, poll.seconds) and self.wait == "spin":
                            raise socket.timeout("timed out")
                resp = conn.read_response(method)
                if resp.will_close:
                    self._drop()
                return resp.status, resp.body, resp.header("content-type")
            except ConnectionRefusedError:
                self._drop()
                raise ServerUnavailable(self.url, "connection refused") from None
            except socket.timeout:
                self._drop()
                raise ServerUnavailable(self.url, f"no reply within {self.timeout_s:g} s") from None
            except (ConnectionClosed, http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError,
                    ConnectionAbortedError) as e:
                # a kept-alive connection the server closed meanwhile: one retry on a new one
                self._drop()
                if reused and attempt == 0:
                    continue
                raise ServerUnavailable(self.url, f"connection lost ({type(e).__name__})") from None
            except (OSError, http.client.HTTPException) as e:
                self._drop()
                raise ServerUnavailable(self.url, f"{type(e).__name__}: {e}") from None
        raise ServerUnavailable(self.url, "connection lost")  # pragma: no cover

    def _early_reply(self, conn, method: str):
        try:
            resp = conn.read_response(method)
        except (OSError, http.client.HTTPException):
            return None
        finally:
            self._drop()
        return resp.status, resp.body, resp.header("content-type")

    # API
    replica: str | None = None  # HTTP: a proxy routes by the session id, the client need not know

    def place(self, model: str) -> str | None:
        return None

    def offers(self, model: str) -> list[dict]:
        return []

    def models(self, gather: bool = False) -> list[dict]:
        return merge_models([self.request("GET", "/models")])

    def health(self) -> dict:
        return self.request("GET", "/healthz")

    def act(self, model: str, sid: str, msg: dict) -> dict:
        return self.request("POST", f"/session/{sid}/act", msg)

    def create(self, model: str, msg: dict) -> dict:
        return self.request("POST", "/session", msg)

    def reset(self, model: str, sid: str, msg: dict) -> dict:
        return self.request("POST", f"/session/{sid}/reset", msg)

    def get(self, model: str, sid: str) -> dict:
        return self.request("GET", f"/session/{sid}")

    def delete(self, model: str, sid: str) -> dict:
        return self.request("DELETE", f"/session/{sid}")

    def close(self) -> None:
        self._drop()


def _poll_readable(sock: socket.socket, seconds: float) -> bool:
    """Poll up to ``seconds`` for bytes on ``sock``; whether they came."""
    deadline = time.perf_counter() + seconds
    fd = sock.fileno()
    while not select.select((fd,), (), (), 0)[0]:
        if time.perf_counter() > deadline:
            return False
        os.sched_yield()
    return True


def _polled_replies(handler, zerror: type, seconds: float):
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


def _zenoh_refusal(err, url: str) -> ServerReplyError | None:
    """The error of a Zenoh error reply carrying the server's error body, else ``None``."""
    data = err.payload.to_bytes() if err is not None else b""
    try:
        body = wire.decode(data) if data else None
    except wire.WireError:
        body = None
    e = body.get("error") if isinstance(body, dict) else None
    if isinstance(e, dict):
        return from_reply(int(e.get("status", 500)), e.get("code"), str(e.get("message", "")), url)
    return None


class ZenohTransport:
    """Queries to the server's queryables (see :mod:`rnrdp_client.protocol`)."""

    def __init__(
        self,
        endpoints: list[str],
        timeout_s: float,
        mode: str = "peer",
        prefix: str = DEFAULT_PREFIX,
        multicast_scouting: bool | None = None,
        config_file: str | None = None,
        wait: str = "auto",
        api_key: str | None = None,
    ):
        import json

        import zenoh

        self._zenoh = zenoh
        self.wait = _check_wait(wait)
        self.timeout_s = timeout_s
        self.prefix = prefix.strip("/")
        self.url = "zenoh:" + ",".join(endpoints) if endpoints else "zenoh"
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        if endpoints:
            conf.insert_json5("connect/endpoints", json.dumps(endpoints))
        if multicast_scouting is None:
            multicast_scouting = not endpoints
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        if endpoints and config_file is None:
            # a lost link to the endpoint is retried every 250 ms (Zenoh's default backs off
            # from 1 s to 4 s: after a server restart the client would lose seconds more)
            conf.insert_json5("connect/retry", json.dumps(ZENOH_RECONNECT))
        try:
            self.session = zenoh.open(conf)
        except Exception as e:  # noqa: BLE001 - zenoh raises its own error type
            raise ServerUnavailable(self.url, f"cannot open a Zenoh session: {e}") from None
        self._attachment = wire.encode({ATTACHMENT_KEY: api_key}) if api_key is not None else None
        self._queriers: dict[str, Any] = {}
        self.replica: str | None = None  # the replica of this transport's session, once placed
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
        with _Poll(self.wait, self.timeout_s + 1.0) as poll:  # the query's own timeout ends a "spin" wait
            return self._first_reply(_polled_replies(replies, self._zenoh.ZError, poll.seconds), key, t0)

    def _close_queriers(self) -> None:
        for q in self._queriers.values():
            try:
                q.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._queriers.clear()

    # API
    GATHER_SETTLE_S = 0.3  # gather=True: a replica set unchanged this long after the first answer is complete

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

    # replicas (rnrdp_client.replicas): a session is placed once, then addressed to its replica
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


def check_server(server: str) -> None:
    """ValueError unless ``server`` is a server string :func:`connect` takes; a bare
    ``HOST:PORT`` is told to add ``http://`` (or to use ``zenoh:``)."""
    if server.startswith(("http://", "https://")) or server == "zenoh" or server.startswith("zenoh:"):
        return
    if "://" not in server:
        raise ValueError(
            f"server {server!r} has no scheme: add http:// (http://{server}) for HTTP, "
            f"or use zenoh / zenoh:ENDPOINT (e.g. zenoh:tcp/{server}) for Zenoh"
        )
    raise ValueError(f"server must be http://HOST:PORT, https://HOST:PORT, zenoh or zenoh:ENDPOINT, got {server!r}")


def connect(server: str, timeout_s: float = 10.0, wait: str = "auto", api_key: str | None = None, **zenoh_kw: Any):
    """The transport for a server string (see the module docstring); ``api_key`` goes
    with every request."""
    check_server(server)
    if server.startswith(("http://", "https://")):
        return HttpTransport(server, timeout_s, wait, api_key=api_key)
    endpoints = [e for e in server[6:].split(",") if e] if server.startswith("zenoh:") else []
    return ZenohTransport(endpoints, timeout_s, wait=wait, api_key=api_key, **zenoh_kw)


def _zenoh_kw(zenoh_mode, zenoh_prefix, zenoh_config, zenoh_multicast) -> dict:
    kw: dict[str, Any] = {}
    if zenoh_mode is not None:
        kw["mode"] = zenoh_mode
    if zenoh_prefix is not None:
        kw["prefix"] = zenoh_prefix
    if zenoh_config is not None:
        kw["config_file"] = zenoh_config
    if zenoh_multicast is not None:
        kw["multicast_scouting"] = zenoh_multicast
    return kw


def list_models(
    server: str,
    timeout_s: float = 10.0,
    *,
    zenoh_mode: str | None = None,
    zenoh_prefix: str | None = None,
    zenoh_config: str | None = None,
    zenoh_multicast: bool | None = None,
    api_key: str | None = None,
) -> list[dict]:
    """Every model the server serves; over Zenoh, of every replica, waiting (at most
    ``timeout_s``) for replicas still being discovered.  One entry per model name, with
    ``replicas``: the ids of the replicas that serve it.  ``api_key``: as for
    :class:`PolicyClient` (default ``$RNRDP_API_KEY``)."""
    t = connect(
        server, timeout_s, api_key=resolve_api_key(api_key), **_zenoh_kw(zenoh_mode, zenoh_prefix, zenoh_config, zenoh_multicast)
    )
    try:
        return t.models(gather=True)
    finally:
        t.close()


# -- the client ----------------------------------------------------------------------------
def _obs_payload(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {str(k): _array(v) for k, v in obs.items()}
    return _array(obs)


def _array(x: Any) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == np.float64:
        a = a.astype(np.float32)  # the server computes in float32 anyway
    elif a.dtype.kind not in "biuf":
        raise TypeError(f"observation arrays must be numeric, got dtype {a.dtype}")
    return a


class PolicyClient:
    """One control session.  Not for concurrent use from several threads (calls are
    serialised by a lock).

    ``metadata`` is the model's ``/models`` entry, fetched when the client is made.
    ``last_timing`` after every act: ``rtt_ms`` (client round trip), ``queue_ms`` and
    ``compute_ms`` (server), ``server_ms``, ``nfe``, ``step``, ``batch``, ``replica_id``.
    ``wait`` is ``"auto"`` (poll, then sleep), ``"spin"`` or ``"block"`` (see the module docstring).

    Sessions and replicas: without ``session_id`` the server names the session when it is
    created (``<replica id>.<hex>``, see :mod:`rnrdp_client.replicas`), so ``session_id``
    is ``None`` until the first :meth:`create` or :meth:`act`.  Over Zenoh the session is
    created on the replica with the fewest sessions and every later request goes to that
    replica alone (``replica_id``).

    Faults: with ``auto_recover=True`` a lost session (evicted, or the server restarted) is
    created again and re-laddered on the current observation; ``recoveries`` counts it.
    ``retry_s`` (default 30 with ``auto_recover``, else 0) retries a ``ServerUnavailable``
    with backoff for up to that many seconds; a session the outage lost (the server
    restarted, or its Zenoh replica is gone) is then re-created and re-laddered, and
    """

    def __init__(
        self,
        server: str,
        model: str | None = None,
        session_id: str | None = None,
        seed: int = 0,
        timeout_s: float = 10.0,
        auto_recover: bool = False,
        *,
        retry_s: float | None = None,
        wait: str = "auto",
        delete_on_close: bool = True,
        zenoh_mode: str | None = None,
        zenoh_prefix: str | None = None,
        zenoh_config: str | None = None,
        zenoh_multicast: bool | None = None,
        api_key: str | None = None,
    ):
        if session_id is not None and not valid_id(session_id):
            raise ValueError(f"session_id {session_id!r} must match [A-Za-z0-9_.-]{{1,128}}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        if retry_s is not None and not retry_s >= 0:
            raise ValueError(f"retry_s must be >= 0, got {retry_s!r}")
        self.server = server
        self.seed = int(seed)
        self.timeout_s = timeout_s
        self.auto_recover = auto_recover
        self.retry_s = float(retry_s) if retry_s is not None else (30.0 if auto_recover else 0.0)
        self.delete_on_close = delete_on_close
        self.session_id: str | None = session_id
        self._own_id = session_id is not None  # kept across re-creations; a server-named one is not
        self._stale_id = False  # the server-named id of a lost session: the next create names a new one
        self.recoveries = 0
        self.outages: list[dict] = []
        self.last_timing: dict[str, Any] = {}
        self._lock = threading.RLock()
        self._live = False  # the server is known to hold this session
        self._closed = False
        self.wait = _check_wait(wait)
        self._t = connect(
            server, timeout_s, wait, api_key=resolve_api_key(api_key),
            **_zenoh_kw(zenoh_mode, zenoh_prefix, zenoh_config, zenoh_multicast),
        )
        try:
            models = self._retrying("models", self._t.models)
            self.metadata: dict = self._pick(models, model)
        except BaseException:
            self._t.close()
            raise
        self.model: str = self.metadata["name"]

    @staticmethod
    def _pick(models: list[dict], model: str | None) -> dict:
        names = [m.get("name") for m in models]
        if model is None:
            if len(models) == 1:
                return models[0]
            raise ModelNotFound(400, "model_required", f"the server serves several models {names}; pass model=")
        for m in models:
            if m.get("name") == model:
                return m
        raise ModelNotFound(404, "unknown_model", f"model {model!r} is not served; served: {names}")

    @property
    def replica_id(self) -> str | None:
        """The replica holding the session: chosen by the client over Zenoh, named by the
        last reply over HTTP."""
        return self._t.replica or self._replica_seen

    _replica_seen: str | None = None

    def _check_open(self) -> None:
        if self._closed:
            raise ClientClosed(
                f"this PolicyClient (session {self.session_id}) is closed; make a new PolicyClient to go on"
            )

    # -- faults -----------------------------------------------------------------------------
    def _retrying(self, op: str, call, *args):
        """``call(*args)``, ServerUnavailable retried for up to ``retry_s`` (an outage the
        call rode out goes to ``outages``)."""
        tries = Attempts(self.retry_s, op)
        while True:
            tries.begin()
            try:
                out = call(*args)
            except ServerUnavailable as e:
                tries.failed(e)
                continue
            self._note_outage(tries)
            return out

    def _note_outage(self, tries: Attempts) -> None:
        o = tries.outage()
        if o is not None:
            self.outages.append(o)

    def _forget_session(self) -> None:
        """The server no longer holds the session: the next request places and creates it
        again (a server-named id is named anew then; until then it names the lost one)."""
        self._live = False
        self._t.replica = None
        self._stale_id = not self._own_id

    def _replica_gone(self) -> list | None:
        """Over Zenoh, after a failed request: the replicas that answer offers now, if the
        session's replica is not among them (it stopped or was restarted: the session is
        lost); ``None`` if it may still be there, or nobody answers."""
        rid = self._t.replica
        if rid is None:
            return None
        try:
            alive = sorted({str(o.get("replica_id")) for o in self._t.offers(self.model)})
        except ServerUnavailable:
            return None
        return alive if alive and rid not in alive else None

    def _lost_with_replica(self, alive: list) -> SessionLost:
        rid, sid = self._t.replica, self.session_id
        self._forget_session()
        return SessionLost(
            404, "unknown_session",
            f"replica {rid!r}, which held session {sid!r}, no longer answers (replicas now: {', '.join(alive)}); "
            "create the session again (auto_recover=True or retry_s > 0 does it)",
            self.server,
        )

    # -- session ops ------------------------------------------------------------------------
    def create(self, first_obs: Any = None) -> dict:
        """Create the session on the server now; with ``first_obs`` it ladders on it, so
        the first :meth:`act` costs one NFE.  An existing session of this id is reset."""
        with self._lock:
            self._check_open()
            return self._retrying("create", self._create, first_obs)

    def _create(self, first_obs: Any = None) -> dict:
        msg: dict[str, Any] = {"model": self.model, "seed": self.seed}
        if self.session_id is not None and not self._stale_id:
            msg["session_id"] = self.session_id
        if first_obs is not None:
            msg["obs"] = _obs_payload(first_obs)
        try:
            info = self._t.create(self.model, msg)
        except BadRequest as e:
            if e.code != "session_conflict" or "session_id" not in msg:
                raise
            info = self._t.reset(self.model, self.session_id, self._reset_msg(first_obs, self.seed))
        self.session_id = info.get("session_id", self.session_id)
        self._stale_id = False
        self._replica_seen = info.get("replica_id", self._replica_seen)
        self._live = True
        return info

    @staticmethod
    def _reset_msg(obs: Any, seed: int | None) -> dict:
        msg: dict[str, Any] = {}
        if seed is not None:
            msg["seed"] = seed
        if obs is not None:
            msg["obs"] = _obs_payload(obs)
        return msg

    def act(self, obs: Any) -> np.ndarray:
        """The action (``(action_dim,)`` float32) for the newest observation ``obs``: a state
        vector, or a dict of arrays holding ``"state"``.  After :meth:`close`:
        :class:`ClientClosed`."""
        with self._lock:
            self._check_open()
            payload = _obs_payload(obs)
            t0 = time.perf_counter()
            recovered, extra_nfe = False, 0
            tries = Attempts(self.retry_s, "act")
            while True:
                tries.begin()
                try:
                    reply = self._act(payload)
                    break
                except SessionLost:
                    # lost while the server was away (it restarted), or evicted / restarted unseen
                    if not (self.auto_recover or (tries.failing and self.retry_s > 0)):
                        self._forget_session()
                        raise
                except SessionBusy as e:
                    if not tries.failing:
                        raise
                    # a retry after a timeout: the act that timed out is still running there
                    tries.failed(ServerUnavailable(self._t.url, f"the timed-out act is still in flight ({e.message})"))
                    continue
                except ServerUnavailable as e:
                    gone = self._replica_gone()
                    if not gone:
                        tries.failed(e)  # sleeps, or raises after retry_s
                        continue
                    tries.note(e)
                    if not (self.auto_recover or self.retry_s > 0):
                        raise self._lost_with_replica(gone) from None
                self.recoveries += 1
                tries.recreated = True
                self._forget_session()
                try:
                    info = self._create(first_obs=obs)
                except ServerUnavailable as e:
                    tries.failed(e)
                    continue
                extra_nfe += int(info.get("nfe", 0))
                recovered = True
            self._note_outage(tries)
            rtt = (time.perf_counter() - t0) * 1e3
            timing = reply.get("timing") or {}
            self._replica_seen = reply.get("replica_id", self._replica_seen)
            self.last_timing = {
                "rtt_ms": rtt,
                "queue_ms": timing.get("queue_ms"),
                "compute_ms": timing.get("compute_ms"),
                "server_ms": timing.get("server_ms"),
                "batch": timing.get("batch"),
                "nfe": int(reply.get("nfe", 0)) + extra_nfe,
                "step": int(reply.get("step", -1)),
                "recovered": recovered,
                "replica_id": self._replica_seen,
            }
            return np.array(reply["action"], dtype=np.float32)

    def _act(self, payload: Any) -> dict:
        msg: dict[str, Any] = {"obs": payload, "model": self.model}
        if self.session_id is None or self._stale_id:
            self._create()  # the server names it (and, over Zenoh, the least loaded replica holds it)
        if not self._live:
            msg["seed"] = self.seed
        else:
            msg["create"] = False
        reply = self._t.act(self.model, self.session_id, msg)
        self._live = True
        return reply

    def reset(self, seed: int | None = None, first_obs: Any = None) -> dict | None:
        """Start a new episode: fresh buffer and history (same seed unless given).  With
        ``first_obs`` it ladders at once."""
        with self._lock:
            self._check_open()
            if seed is not None:
                self.seed = int(seed)
            return self._retrying("reset", self._reset, seed, first_obs)

    def _reset(self, seed: int | None, first_obs: Any) -> dict | None:
        if not self._live:
            if first_obs is not None:
                return self._create(first_obs)
            return None
        try:
            return self._t.reset(self.model, self.session_id, self._reset_msg(first_obs, seed))
        except SessionLost:
            pass
        except ServerUnavailable:
            if self._replica_gone() is None:
                raise
        # a new episode on a lost session: as good as a fresh one
        self._forget_session()
        if first_obs is not None:
            return self._create(first_obs)
        return None

    def info(self) -> dict:
        """The server's summary of this session (``GET /session/{id}``)."""
        with self._lock:
            self._check_open()
            if self.session_id is None:
                raise SessionLost(404, "unknown_session", "this client has not created its session yet (no create or act)")
            return self._retrying("info", self._t.get, self.model, self.session_id)

    def health(self) -> dict:
        with self._lock:
            self._check_open()
            return self._retrying("health", self._t.health)

    def close(self) -> None:
        """Delete the session on the server (best effort) and close the connection; the
        client cannot be used after it (:class:`ClientClosed`)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._live and self.delete_on_close:
                try:
                    self._t.delete(self.model, self.session_id)
                except RnrdpError:
                    pass
            self._live = False
            self._t.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PolicyClient({self.server!r}, model={self.model!r}, session_id={self.session_id!r}, seed={self.seed})"
