"""The HTTP API: FastAPI for the schema and the cold routes, a lean ASGI path for acts.

``POST /session/{id}/act`` is answered by :class:`ActFastPath`, a few lines of ASGI in
front of FastAPI that read the raw body, decode it once and hand it to the engine: no
dependency injection, no pydantic on the hot path.  The FastAPI route of the same path
exists for the OpenAPI schema and serves the identical handler when the fast path is off
(``ServeConfig.fast_path=False``).

Content negotiation: bodies are msgpack (``application/msgpack``) or JSON
(``application/json``), named by Content-Type; a body under any other Content-Type, or
none, is refused with 415.  A reply uses the format named by ``Accept`` if it names one of
the two, else the request's format; a request without a usable Content-Type (bodiless
GET/DELETE/POST, or a refused one such as curl's default form encoding) is answered in
JSON, readable in a terminal.

With API keys (:mod:`rnrdp_server.auth`) :class:`AuthGate`, outermost, refuses every
request but ``GET /healthz`` that lacks ``Authorization: Bearer KEY`` of a known key (401)
and puts the key's name in the scope; the session routes act for that owner only.  A body
must arrive within ``--body-timeout-s`` (408, connection closed), so half-sent bodies do
not hold connections; an oversized one gets its 413 at once, unread (what is left of it
is bounded by the connection's protocol, :mod:`rnrdp_server.http_conn`).
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from rnrdp_client import wire
from rnrdp_client.protocol import ERROR_CODES, ID_PATTERN, JSON_TYPES, MSGPACK_TYPES, NAME_PATTERN, error_body, id_refusal, valid_id
from rnrdp_server import schemas
from rnrdp_server.auth import KeyRing, bearer_token
from rnrdp_server.engine import Engine
from rnrdp_server.errors import ApiError, body_error
from rnrdp_server.http_body import DRAIN_SCOPE_KEY, _asgi_chunks, read_limited
from rnrdp_server.replica import ReplicaHeader

log = logging.getLogger("rnrdp_server.http")

MSGPACK, JSON = "msgpack", "json"
_MEDIA = {MSGPACK: wire.MSGPACK, JSON: wire.JSON}


# -- content negotiation ---------------------------------------------------------------
def _media_of(value: str | None) -> str | None:
    """``msgpack`` / ``json`` for a Content-Type value, ``None`` for anything else."""
    if not value:
        return None
    t = value.split(";", 1)[0].strip().lower()
    if t in MSGPACK_TYPES:
        return MSGPACK
    if t in JSON_TYPES or (t.startswith("application/") and t.endswith("+json")):
        return JSON
    return None


def request_format(content_type: str | None) -> str:
    """Format of a request body: ``msgpack`` or ``json``; ApiError 415 for any other
    Content-Type or none."""
    f = _media_of(content_type)
    if f is None:
        got = f"Content-Type {content_type!r} is not supported" if content_type else "the request has no Content-Type"
        raise ApiError(
            "unsupported_media_type",
            f"{got}; send the body as application/msgpack or application/json "
            "(curl: -H 'Content-Type: application/json')",
        )
    return f


def reply_format(accept: str | None, default: str) -> str:
    if accept:
        for part in accept.split(","):
            f = _media_of(part)
            if f is not None:
                return f
    return default


def encode(body: Any, fmt: str) -> bytes:
    return wire.encode(body) if fmt == MSGPACK else wire.encode_json(body)


def decode(data: bytes, fmt: str) -> Any:
    try:
        return wire.decode(data) if fmt == MSGPACK else wire.decode_json(data)
    except wire.WireError as e:
        raise body_error(e) from None


def _future_done(loop: asyncio.AbstractEventLoop):
    fut = loop.create_future()

    def set_result(status: int, body: dict) -> None:
        loop.call_soon_threadsafe(_resolve, fut, (status, body))

    return fut, set_result


def _resolve(fut: asyncio.Future, value) -> None:
    if not fut.done():
        fut.set_result(value)


class Api:
    """Route logic shared by the FastAPI routes and the ASGI fast path."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.limit = engine.cfg.max_body_bytes
        self.body_timeout_s = engine.cfg.body_timeout_s
        self.metrics = engine.metrics

    async def call_async(self, op: str, fn, *args, **kw) -> tuple[int, dict]:
        """Run an engine method that answers through a ``done`` callback (after ``args``)."""
        fut, done = _future_done(asyncio.get_running_loop())
        fn(*args, done, **kw)
        return await fut

    async def handle(self, op: str, fmt: str, coro_or_fn, t0: float) -> tuple[int, bytes, str, bool]:
        """Run ``coro_or_fn`` (an awaitable or a callable returning a body) and encode the
        reply or the ApiError it raised; records metrics.  The last item: whether the
        connection must close after the reply (a body that was not read to its end)."""
        close = False
        try:
            if asyncio.iscoroutine(coro_or_fn):
                status, body = await coro_or_fn
            else:
                status, body = 200, coro_or_fn()
        except ApiError as e:
            status, body = e.status, e.body()
            close = getattr(e, "close", False)
        except Exception as e:  # noqa: BLE001 - never let one request take the server down
            log.exception("%s failed", op)
            status, body = 500, error_body("internal_error", f"{type(e).__name__}: {e}")
        t1 = time.perf_counter()
        timing = body.get("timing") if status < 400 else None
        if isinstance(timing, dict):
            timing["server_ms"] = (t1 - t0) * 1e3
        try:
            data = encode(body, fmt)
        except wire.WireError as e:
            log.exception("could not encode %s reply", op)
            status, data = 500, encode(error_body("internal_error", f"reply encoding failed: {e}"), fmt)
        self.metrics.observe_request("http", op, status, t1 - t0)
        return status, data, _MEDIA[fmt], close

    async def act_body(self, sid: str, body: bytes, fmt_in: str, owner: str | None) -> tuple[int, dict]:
        msg = decode(body, fmt_in)
        return await self.call_async("act", self.engine.act, sid, msg, owner=owner)


OWNER = "rnrdp.owner"  # the scope entry AuthGate fills: the API key name (None: open server)
OPEN_PATHS = ("/healthz",)


def _owner(scope) -> str | None:
    return scope.get(OWNER)


class AuthGate:
    """ASGI wrapper: with API keys, a request to anything but :data:`OPEN_PATHS` needs
    ``Authorization: Bearer KEY`` of a known key; refused with 401 ``unauthorized`` before
    its body is read.  The key's name goes into the scope for the routes."""

    def __init__(self, app, keys: KeyRing, metrics):
        self.app = app
        self.keys = keys
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] == "websocket":  # none are served; none get past the gate either
            await send({"type": "websocket.close", "code": 1008})
            return
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS:
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        auth, accept, ctype = _header_values(scope, (b"authorization", b"accept", b"content-type"))
        try:
            scope[OWNER] = self.keys.owner(bearer_token(auth))
        except ApiError as e:
            fmt = reply_format(accept, _media_of(ctype) or JSON)
            # connection: close, as its body (if any) is never read
            extra = ((b"www-authenticate", b'Bearer realm="rnrdp"'), (b"connection", b"close"))
            await _send_reply(send, e.status, encode(e.body(), fmt), _MEDIA[fmt], extra)
            self.metrics.observe_request("http", "auth", e.status, time.perf_counter() - t0)
            return
        await self.app(scope, receive, send)


def _header_values(scope, names: tuple[bytes, ...]) -> list[str | None]:
    """The values of the request headers ``names`` (lowercase), ``None`` where absent."""
    out: list[str | None] = [None] * len(names)
    for k, v in scope["headers"]:
        if k in names:
            out[names.index(k)] = v.decode("latin-1")
    return out


async def _send_reply(send, status: int, data: bytes, media: str, extra=()) -> None:
    headers = [(b"content-type", media.encode()), (b"content-length", str(len(data)).encode()), *extra]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": data})


def error_response(err: ApiError, fmt: str, close: bool = False) -> Response:
    headers = {"connection": "close"} if close else None
    return Response(encode(err.body(), fmt), status_code=err.status, media_type=_MEDIA[fmt], headers=headers)


class ActFastPath:
    """ASGI wrapper answering ``POST /session/{id}/act`` without going through FastAPI."""

    def __init__(self, app, api: Api):
        self.app = app
        self.api = api

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "POST":
            path: str = scope["path"]
            if path.startswith("/session/") and path.endswith("/act") and path.count("/") == 3:
                await self._act(scope, receive, send, path[9:-4])
                return
        await self.app(scope, receive, send)

    async def _act(self, scope, receive, send, sid: str) -> None:
        t0 = time.perf_counter()
        api = self.api
        ctype, accept, clen = _header_values(scope, (b"content-type", b"accept", b"content-length"))
        fmt_in = _media_of(ctype)
        fmt_out = reply_format(accept, fmt_in or JSON)

        async def run():
            drains = scope.get(DRAIN_SCOPE_KEY, False)
            body = await read_limited(_asgi_chunks(receive), clen, api.limit, api.body_timeout_s, drains)
            fmt = fmt_in if fmt_in is not None else request_format(ctype)  # (that raises the 415)
            if not valid_id(sid):
                raise ApiError("invalid_id", id_refusal(sid))
            return await api.act_body(sid, body, fmt, _owner(scope))

        status, data, media, close = await api.handle("act", fmt_out, run(), t0)
        await _send_reply(send, status, data, media, ((b"connection", b"close"),) if close else ())


# -- FastAPI app ---------------------------------------------------------------------------
def _both(schema_name: str, description: str) -> dict:
    ref = schemas.ref(schema_name)
    return {"description": description, "content": {wire.MSGPACK: {"schema": ref}, wire.JSON: {"schema": ref}}}


def _errors(*codes: int) -> dict:
    out = {}
    for c in codes:
        names = sorted(k for k, (s, _) in ERROR_CODES.items() if s == c)
        out[c] = _both("ErrorResponse", "Error: " + ", ".join(names))
    return out


def _body(schema_name: str, required: bool) -> dict:
    ref = schemas.ref(schema_name)
    return {"requestBody": {"required": required, "content": {wire.MSGPACK: {"schema": ref}, wire.JSON: {"schema": ref}}}}


def _allowed_methods(app, path: str) -> list[str]:
    """Every method some route of ``app`` takes at ``path`` (the 405 reply's ``Allow``)."""
    out: set[str] = set()
    for route in app.routes:
        regex, methods = getattr(route, "path_regex", None), getattr(route, "methods", None)
        if regex is not None and methods and regex.match(path):
            out |= set(methods)
    return sorted(out)


_SID = Path(pattern=ID_PATTERN, max_length=128, description="Session id ([A-Za-z0-9_.-], at most 128 chars, not dots alone)")
_NAME = Path(pattern=NAME_PATTERN, max_length=64, description="Model name")
_PATH_PARAMS = {"session_id": _SID, "name": _NAME}


@dataclass(frozen=True)
class Call:
    """What a route hands the engine: the path parameters, the caller's API key name and
    the decoded body (``None``: no body, or a route that takes none)."""

    owner: str | None
    msg: Any = None
    session_id: str | None = None
    name: str | None = None


@dataclass(frozen=True)
class Route:
    """One route of the API, declared once: the engine call and the OpenAPI description.

    ``run(engine, call)`` returns the 200 body, or with ``deferred`` is
    ``run(engine, call, done)`` and the engine answers ``done(status, body)`` later.
    ``body`` names the request schema (``None``: the route reads no body); a body that is
    not ``body_required`` may be empty, which means "no options".  The reply status of a
    deferred route is the engine's; ``status_code`` is what the schema promises.
    """

    method: str
    path: str
    name: str  # the handler's name: the OpenAPI operationId is made from it
    op: str  # the request metrics' op label
    run: Callable[..., Any]
    summary: str
    reply: str  # schema of the success reply
    reply_doc: str
    errors: tuple[int, ...] = ()
    deferred: bool = False
    body: str | None = None
    body_required: bool = False
    status_code: int = 200
    description: str | None = None
    tag: str = "sessions"

    @property
    def params(self) -> list[str]:
        return re.findall(r"{(\w+)}", self.path)


_ALL_ERRORS = (400, 404, 408, 409, 410, 413, 415, 422, 429, 500, 503)

ROUTES = (
    Route(
        "POST", "/session/{session_id}/act", "act", "act",
        lambda e, c, done: e.act(c.session_id, c.msg, done, owner=c.owner), deferred=True,
        summary="One observation in, one action out",
        description=(
            "Push the newest observation into the session and return its next action.  An unknown id creates the "
            "session (unless create=false) and ladders on this first observation: an RNR-DP session's first act costs "
            "f NFEs, later acts 1; a DP session's act costs K NFEs once per T_a acts, 0 otherwise."
        ),
        reply="ActReply", reply_doc="The action", errors=_ALL_ERRORS, body="ActRequest", body_required=True,
    ),
    Route(
        "POST", "/session", "create", "create",
        lambda e, c, done: e.create(c.msg, done, owner=c.owner), deferred=True,
        summary="Create a session (optionally laddering on a first observation)",
        reply="SessionSummary", reply_doc="The new session", status_code=201,
        errors=(400, 404, 408, 409, 413, 415, 422, 429, 500, 503), body="CreateRequest",
    ),
    Route(
        "POST", "/session/{session_id}/reset", "reset", "reset",
        lambda e, c, done: e.reset(c.session_id, c.msg, done, owner=c.owner), deferred=True,
        summary="Start a new episode in the session",
        description="Fresh relay buffer / chunk queue and observation history; same seed unless given.  With obs it ladders at once.",
        reply="SessionSummary", reply_doc="The reset session",
        errors=(400, 404, 408, 409, 410, 413, 415, 422, 500, 503), body="ResetRequest",
    ),
    Route(
        "GET", "/session/{session_id}", "get_session", "get", lambda e, c: e.get(c.session_id, c.owner),
        summary="Session state summary", reply="SessionSummary", reply_doc="The session", errors=(404, 410, 422),
    ),
    Route(
        "GET", "/session", "list_sessions", "sessions", lambda e, c: e.sessions(c.owner),
        summary="The caller's sessions",
        description="Summaries of the sessions of the caller's API key (on a server without keys: every session).",
        reply="SessionList", reply_doc="The sessions",
    ),
    Route(
        "DELETE", "/session/{session_id}", "delete_session", "delete", lambda e, c: e.delete(c.session_id, c.owner),
        summary="Drop a session", reply="DeleteReply", reply_doc="The session is gone", errors=(404, 409, 410, 422),
    ),
    Route(
        "GET", "/models", "models", "models", lambda e, c: e.models(),
        summary="Every served model's metadata (fetch this first)", reply="ModelList", reply_doc="The models", tag="models",
    ),
    Route(
        "GET", "/models/{name}", "model", "model", lambda e, c: e.model(c.name),
        summary="One model's metadata", reply="ModelInfo", reply_doc="The model", errors=(404, 422), tag="models",
    ),
    Route(
        "GET", "/healthz", "healthz", "healthz", lambda e, c: e.health(),
        summary="Liveness", reply="Health", reply_doc="The server is up", tag="server",
    ),
)


def add_route(app: FastAPI, api: Api, route: Route) -> None:
    """Declare ``route`` on ``app``: one handler doing, in order, formats, body (read within
    the limits, then decoded), the engine call, the reply encoding and the error mapping
    (:meth:`Api.handle`).  The handler's signature is made from the path so that FastAPI
    validates the path parameters (422) and documents them."""
    engine = api.engine

    async def handler(request: Request, **params: str) -> Response:
        t0 = time.perf_counter()
        fin, fout = formats(request)
        owner = _owner(request.scope)
        if route.body is None:
            return _respond(*await api.handle(route.op, fout, lambda: route.run(engine, Call(owner, None, **params)), t0))

        async def run() -> tuple[int, dict]:
            msg = await _message(request, fin, api, route.body_required)
            return await api.call_async(route.op, route.run, engine, Call(owner, msg, **params))

        return _respond(*await api.handle(route.op, fout, run(), t0))

    handler.__name__ = handler.__qualname__ = route.name
    handler.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [inspect.Parameter("request", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Request)]
        + [inspect.Parameter(p, inspect.Parameter.KEYWORD_ONLY, default=_PATH_PARAMS[p], annotation=str) for p in route.params]
    )
    app.add_api_route(
        route.path, handler, methods=[route.method], name=route.name, status_code=route.status_code,
        summary=route.summary, description=route.description, response_model=getattr(schemas, route.reply),
        responses={route.status_code: _both(route.reply, route.reply_doc), **_errors(*route.errors)},
        openapi_extra=_body(route.body, route.body_required) if route.body else None, tags=[route.tag],
    )


def formats(request: Request) -> tuple[str, str]:
    """(body format, reply format); a body without a usable Content-Type is refused
    (request_format) before it is decoded, and the reply is then JSON."""
    fin = _media_of(request.headers.get("content-type")) or JSON
    return fin, reply_format(request.headers.get("accept"), fin)


def _respond(status: int, data: bytes, media: str, close: bool = False) -> Response:
    return Response(data, status_code=status, media_type=media, headers={"connection": "close"} if close else None)


async def _message(request: Request, fin: str, api: Api, required: bool) -> Any:
    """The decoded body: read within the limits, then refused (415) without a usable
    Content-Type.  An optional body may be absent (``None``) but not say null."""
    body = await read_limited(
        request.stream(), request.headers.get("content-length"), api.limit, api.body_timeout_s,
        request.scope.get(DRAIN_SCOPE_KEY, False),
    )
    if not body and not required:
        return None
    request_format(request.headers.get("content-type"))
    msg = decode(body, fin)
    if msg is None and not required:  # a body that says null is not the absent body (which means "no options")
        raise ApiError("malformed_body", "the body is null; send a map (msgpack map / JSON object) or no body at all")
    return msg


def build_app(engine: Engine, keys: KeyRing | None = None) -> Any:
    """The ASGI application: FastAPI wrapped by the act fast path unless disabled, and by
    :class:`AuthGate` when ``keys`` hold any."""
    keys = keys or KeyRing()
    api = Api(engine)
    app = FastAPI(
        title="rnrdp policy server",
        version="1",
        description=(
            "Responsive Noise-Relaying Diffusion Policy server: one noise-relaying buffer (or DP chunk queue) per "
            "control session, one action per observation.  Bodies are msgpack (default) or JSON."
        ),
    )
    app.state.engine = engine
    _add_error_handlers(app)
    for route in ROUTES:
        add_route(app, api, route)

    @app.get(
        "/metrics",
        summary="Prometheus metrics",
        response_class=Response,
        responses={200: {"description": "Prometheus text exposition", "content": {"text/plain": {"schema": {"type": "string"}}}}},
        tags=["server"],
    )
    async def metrics():
        return Response(engine.metrics.render(), media_type=engine.metrics.content_type)

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        for name, sch in schemas.component_schemas().items():
            comps.setdefault(name, sch)
        for name in ("HTTPValidationError", "ValidationError"):
            comps.pop(name, None)
        schemas.fit_to_server(doc, engine.models()["models"], secured=keys.enabled, open_paths=OPEN_PATHS)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]
    out = ActFastPath(app, api) if engine.cfg.fast_path else app
    out = AuthGate(out, keys, engine.metrics) if keys.enabled else out
    return ReplicaHeader(out, engine.replica_id)


def _add_error_handlers(app: FastAPI) -> None:
    """Every refusal, FastAPI's and Starlette's own included, as the API's error body."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        return error_response(exc, formats(request)[1], close=getattr(exc, "close", False))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        where = ".".join(str(x) for x in errs[0].get("loc", ())) if errs else "request"
        loc = errs[0].get("loc", ("",)) if errs else ("",)
        code = "invalid_id" if loc[0] == "path" else "invalid_request"
        msg = f"{where}: {errs[0].get('msg', 'invalid')}" if errs else "invalid request"
        if code == "invalid_id" and len(loc) > 1:  # the path parameter's own refusal, not the regex
            value = request.path_params.get(str(loc[1]))
            msg = id_refusal(value) if loc[1] == "session_id" else id_refusal(value, "model name", 64)
        return error_response(ApiError(code, msg, 422), formats(request)[1])

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "invalid_request")
        resp = error_response(ApiError(code, str(exc.detail), exc.status_code), formats(request)[1])
        resp.headers.update(exc.headers or {})
        if exc.status_code == 405:  # Starlette's Allow names the first matching route's methods only
            resp.headers["allow"] = ", ".join(_allowed_methods(app, request.url.path))
        return resp

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception):
        log.exception("unhandled error")
        return error_response(ApiError("internal_error", f"{type(exc).__name__}: {exc}"), formats(request)[1])
