"""openpi's websocket protocol: ``rnrdp-serve --openpi-ws HOST:PORT``.

A robot driven by openpi's client (``openpi_client.websocket_client_policy``) connects
here unchanged.  What this speaks, as that client expects it:

* every message is one msgpack object, ndarrays written as openpi's msgpack-numpy maps
  (byte-string keys ``__ndarray__``, ``data``, ``dtype``, ``shape``; decoded here without
  pickle, with the dtype whitelist of :mod:`rnrdp_client.wire`);
* on connect the server sends the metadata message first: the served model's ``/models``
  entry plus ``session_id``, ``seed`` and ``obs_key_map`` (the keys ``infer`` accepts);
* each ``infer(obs)`` is one binary message answered by one: ``{"actions": (n, C_a)
  float32, "server_timing": {"infer_ms", "prev_total_ms"}, "step", "nfe"}``;
* a refused request is answered by a text message (the client raises it as a
  ``RuntimeError``); the connection and its session stay as they were.

One session per connection (:class:`~rnrdp_server.engine.Engine`, the path HTTP and Zenoh
use): created on connect, seeded from ``?seed=N`` or else the connection counter (the
``k``-th connection since start gets seed ``k``, counted from 0), deleted on disconnect.
The model: ``?model=NAME`` or the first path segment (``ws://host:port/NAME``), else
``--openpi-model``, else the only one served.  API keys (``--api-keys``): the
``Authorization: Api-Key KEY`` header openpi's client sends (``Bearer KEY`` works too),
checked on connect; a connection without a good one is closed (1008) with the reason.
"""

from __future__ import annotations

import errno
import itertools
import json
import logging
import threading
import time
from typing import Any
from urllib.parse import parse_qs, urlsplit

import msgpack
import numpy as np

from rnrdp_client import wire
from rnrdp_server.auth import KeyRing
from rnrdp_server.config import OpenpiConfig, SpecError, parse_host_port
from rnrdp_server.errors import ApiError

log = logging.getLogger("rnrdp_server.openpi")

PREFIXES = ("", "observation/", "observation.")  # the default rule's spellings of a model key
POLICY_VIOLATION, INTERNAL_ERROR = 1008, 1011
_ND = (b"__ndarray__", b"data", b"dtype", b"shape")
_NPGENERIC = b"__npgeneric__"


# -- openpi's msgpack-numpy ----------------------------------------------------------------
def _object_hook(m: dict) -> Any:
    if _ND[0] in m:
        try:
            return wire.unpack_ndarray({(k.decode() if isinstance(k, bytes) else k): v for k, v in m.items()})
        except UnicodeDecodeError:
            raise wire.WireError("ndarray map has a key that is not UTF-8") from None
    if _NPGENERIC in m:
        dt, v = m.get(b"dtype"), m.get(b"data")
        if dt not in wire.ALLOWED_DTYPES or type(v) not in (int, float, bool):
            raise wire.WireError(f"numpy scalar of dtype {dt!r} holding {type(v).__name__} is not allowed")
        return v
    return m


def _ext_hook(code: int, data: bytes) -> Any:
    raise wire.WireError(f"msgpack ext type {code} is not allowed")


def unpackb(data: bytes) -> Any:
    """One openpi message; :class:`rnrdp_client.wire.WireError` naming what is wrong."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False, object_hook=_object_hook, ext_hook=_ext_hook)
    except wire.WireError:
        raise
    except msgpack.StackError:
        raise wire.NestingError("message nests deeper than the parser's stack") from None
    except Exception as e:  # noqa: BLE001 - any parser failure is a bad message
        raise wire.WireError(f"not a valid msgpack message ({type(e).__name__}: {e})") from None
    if isinstance(obj, (dict, list)):
        wire.check_depth(obj)
    return obj


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        m = wire.pack_ndarray(obj)
        return {_ND[0]: True, _ND[1]: m["data"], _ND[2]: m["dtype"], _ND[3]: m["shape"]}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """``obj`` as openpi's client unpacks it (ndarrays as its msgpack-numpy maps)."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


# -- observation keys ----------------------------------------------------------------------
def load_obs_map(path: str, served_keys: set[str]) -> dict[str, str | None]:
    """``--openpi-obs-map FILE``: a JSON object, openpi key -> model key (``null``: the
    key is accepted and dropped, e.g. ``prompt``); SpecError naming the file and entry."""
    where = f"--openpi-obs-map {path}"
    try:
        table = json.loads(open(path, encoding="utf-8").read())
    except FileNotFoundError:
        raise SpecError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SpecError(f"{where}: not a JSON file ({e})") from None
    if not isinstance(table, dict) or not table:
        raise SpecError(f"{where}: expected a non-empty JSON object of openpi key -> model key")
    for k, v in table.items():
        if v is not None and v not in served_keys:
            raise SpecError(f"{where}: {k!r} maps to {v!r}, which no served model takes (obs keys: {sorted(served_keys)})")
    return table


def default_map(obs_keys: list[str]) -> dict[str, str]:
    """The default rule: each model key ``K`` as ``K``, ``observation/K`` or ``observation.K``."""
    return {p + k: k for k in obs_keys for p in PREFIXES}


def _flatten(obs: dict, prefix: str = "") -> dict[str, Any]:
    """Nested maps as ``/``-joined keys (``{"observation": {"state": x}}`` -> ``observation/state``)."""
    out: dict[str, Any] = {}
    for k, v in obs.items():
        if not isinstance(k, str):
            raise ApiError("invalid_obs", f"observation key {k!r} is not a string")
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def map_obs(obs: Any, table: dict[str, str | None], obs_keys: list[str]) -> dict[str, Any]:
    """The model's observation from an openpi one (ApiError ``invalid_obs`` naming the key)."""
    if not isinstance(obs, dict):
        raise ApiError("invalid_obs", f"an openpi observation is a map of named arrays, got {type(obs).__name__}")
    out: dict[str, Any] = {}
    came_from: dict[str, str] = {}
    for k, v in _flatten(obs).items():
        if k not in table:
            raise ApiError("invalid_obs", f"observation key {k!r} is not one this model takes; accepted: {sorted(table)}")
        mk = table[k]
        if mk is None:
            continue
        if mk in out:
            raise ApiError("invalid_obs", f"observation keys {came_from[mk]!r} and {k!r} both give the model's {mk!r}")
        out[mk], came_from[mk] = v, k
    missing = [k for k in obs_keys if k not in out]
    if missing:
        k = missing[0]
        names = sorted(o for o, m in table.items() if m == k)
        raise ApiError("invalid_obs", f"observation has no {k!r} (send it as {' or '.join(map(repr, names))})")
    return out


# -- the server ----------------------------------------------------------------------------
def _call(fn, *args, **kw) -> tuple[int, dict]:
    """An engine operation that answers through ``done``, waited for on this thread."""
    box: list[tuple[int, dict]] = []
    ev = threading.Event()

    def done(status: int, body: dict) -> None:
        box.append((status, body))
        ev.set()

    fn(*args, done, **kw)
    ev.wait()
    return box[0]


def _raise_for(status: int, body: dict) -> dict:
    if status >= 400:
        err = body.get("error", {}) if isinstance(body, dict) else {}
        raise ApiError(err.get("code", "internal_error"), err.get("message", str(body)), status)
    return body


def _reason(e: ApiError) -> str:
    """A close reason (at most 123 bytes of UTF-8)."""
    return f"{e.code}: {e.message}".encode()[:123].decode("utf-8", "ignore")


def _api_key(headers) -> str | None:
    value = headers.get("Authorization")
    if not value:
        return None
    scheme, _, token = value.strip().partition(" ")
    return (token.strip() or None) if scheme.lower() in ("api-key", "bearer") else None


class OpenpiFrontend:
    """The websocket server of ``--openpi-ws``: one thread per connection, each holding one
    session of ``engine``."""

    def __init__(self, engine, cfg: OpenpiConfig, keys: KeyRing | None = None):
        self.engine = engine
        self.cfg = cfg
        self.keys = keys or KeyRing()
        if cfg.model is not None and cfg.model not in engine.runners:
            raise SpecError(f"--openpi-model {cfg.model!r} is not served; served: {', '.join(engine.runners)}")
        self.default_model = cfg.model or engine.default_model
        obs_keys = {n: list(r.metadata["obs_keys"]) for n, r in engine.runners.items()}
        served = {k for ks in obs_keys.values() for k in ks}
        fixed = load_obs_map(cfg.obs_map, served) if cfg.obs_map else None
        self.tables = {n: dict(fixed) if fixed else default_map(ks) for n, ks in obs_keys.items()}
        self.obs_keys = obs_keys
        self._seeds = itertools.count()
        self._seed_lock = threading.Lock()
        self._server = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        host, _ = parse_host_port(self.cfg.bind)
        return f"ws://[{host}]:{self.port}" if ":" in host else f"ws://{host}:{self.port}"

    def start(self) -> None:
        from websockets.sync.server import serve

        host, port = parse_host_port(self.cfg.bind)
        try:
            self._server = serve(
                self._handle, host, port, compression=None, max_size=self.engine.cfg.max_body_bytes,
                process_request=self._health,
            )
        except OSError as e:
            why = "the port is in use" if e.errno == errno.EADDRINUSE else e.strerror or str(e)
            raise SpecError(f"--openpi-ws {self.cfg.bind}: cannot listen there: {why}") from None
        self.port = self._server.socket.getsockname()[1]
        threading.Thread(target=self._server.serve_forever, name="rnrdp-openpi", daemon=True).start()
        log.info("openpi websocket server on %s", self.url)

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()  # closes the connections; their handlers delete their sessions
            self._server = None

    @staticmethod
    def _health(conn, request):
        if urlsplit(request.path).path.rstrip("/") == "/healthz":  # as openpi's own server answers
            return conn.respond(200, "OK\n")
        return None

    # -- a connection ---------------------------------------------------------------------
    def _model_and_seed(self, path: str) -> tuple[str, int]:
        parts = urlsplit(path)
        q = parse_qs(parts.query)
        seg = parts.path.strip("/").split("/")[0] or None
        named = q.get("model", [None])[-1]
        if seg and named and seg != named:
            raise ApiError("invalid_request", f"the path names model {seg!r} but ?model= names {named!r}")
        model = named or seg or self.default_model
        if model is None:
            raise ApiError("model_required", f"several models are served ({', '.join(self.engine.runners)}): "
                                             "connect to ws://HOST:PORT/NAME or ?model=NAME")
        if model not in self.engine.runners:
            raise ApiError("unknown_model", f"unknown model {model!r}; served: {', '.join(self.engine.runners)}")
        given = q.get("seed", [None])[-1]
        if given is not None:
            try:
                return model, int(given)
            except ValueError:
                raise ApiError("invalid_request", f"?seed= must be an integer, got {given!r}") from None
        with self._seed_lock:
            return model, next(self._seeds)

    def _open(self, conn) -> tuple[str, str, str | None, int]:
        """(model, session id, owner, seed) of a new connection; ApiError refuses it."""
        owner = None
        if self.keys.enabled:
            key = _api_key(conn.request.headers)
            if key is None:
                raise ApiError("unauthorized", "this server needs an API key: WebsocketClientPolicy(..., api_key=KEY) "
                                               "sends it as 'Authorization: Api-Key KEY'")
            owner = self.keys.owner(key)
        model, seed = self._model_and_seed(conn.request.path)
        body = _raise_for(*_call(self.engine.create, {"model": model, "seed": seed}, owner=owner))
        return model, body["session_id"], owner, seed

    def _handle(self, conn) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            model, sid, owner, seed = self._open(conn)
        except ApiError as e:
            conn.close(POLICY_VIOLATION if e.status < 500 else INTERNAL_ERROR, _reason(e))
            return
        try:
            meta = {**self.engine.model(model), "session_id": sid, "seed": seed, "obs_key_map": self.tables[model]}
            conn.send(packb(meta))
            prev_total_ms = None
            for msg in conn:
                t0 = time.perf_counter()
                reply = self._infer(model, sid, owner, msg, prev_total_ms)
                conn.send(reply)
                prev_total_ms = (time.perf_counter() - t0) * 1e3
        except ConnectionClosed:
            pass
        finally:
            try:
                self.engine.delete(sid, owner)
            except ApiError:  # evicted, or handed to another replica by a drain
                pass

    def _infer(self, model: str, sid: str, owner: str | None, msg, prev_total_ms: float | None) -> bytes | str:
        """One ``infer``: the binary reply, or the text of a refusal (nothing changed)."""
        t0 = time.perf_counter()
        status = 200
        try:
            if not isinstance(msg, bytes):
                raise ApiError("malformed_body", "infer takes a binary msgpack message (openpi_client.msgpack_numpy), got text")
            try:
                obs = unpackb(msg)
            except wire.WireError as e:
                raise ApiError("malformed_body", str(e)) from None
            obs = map_obs(obs, self.tables[model], self.obs_keys[model])
            body = _raise_for(*_call(self.engine.act, sid, {"obs": obs, "create": False}, inline=True, owner=owner))
            actions = body["action"][None]
            pcfg = self.engine.runners[model].policy.cfg
            if pcfg.kind != "rnrdp":  # the rest of the plan, executed by the client: the next infer re-plans
                actions = np.concatenate([actions, self.engine.take_queued(sid, owner)])
            timing = {"infer_ms": (time.perf_counter() - t0) * 1e3}
            if prev_total_ms is not None:
                timing["prev_total_ms"] = prev_total_ms
            out: bytes | str = packb({"actions": actions, "server_timing": timing, "step": body["step"], "nfe": body["nfe"]})
        except ApiError as e:
            status = e.status
            out = f"{e.code} ({e.status}): {e.message}"
        except Exception as e:  # noqa: BLE001 - the connection outlives a server fault
            log.exception("openpi infer failed")
            status = 500
            out = f"internal_error (500): {type(e).__name__}: {e}"
        self.engine.metrics.observe_request("openpi", "infer", status, time.perf_counter() - t0)
        return out
