"""Names shared by the server and the client: routes, Zenoh key expressions, error codes.

HTTP routes
===========

=========================  =====================================================
``POST   /session``        create a session (optionally laddering on a first obs)
``POST   /session/{id}/act``    one observation in, one action out
``POST   /session/{id}/reset``  restart the session's episode (same seed by default)
``GET    /session/{id}``        state summary
``GET    /session``             the caller's sessions (with API keys: its key's only)
``DELETE /session/{id}``        drop the session
``GET    /models``              every served model's metadata
``GET    /models/{name}``       one model's metadata
``GET    /healthz``             liveness + a few counters
``GET    /metrics``             Prometheus text exposition
=========================  =====================================================

Zenoh key expressions (``<p>`` is the prefix, ``rnrdp`` unless configured)
=========================================================================

========================================  =======================================
``<p>/models``                            the server's models (every server answers)
``<p>/healthz``                           health
``<p>/<model>/metadata``                  one model's metadata
``<p>/<model>/session/create``            create (payload as ``POST /session``)
``<p>/<model>/session/<id>/act``          act (payload as ``POST .../act``)
``<p>/<model>/session/<id>/reset``        reset
``<p>/<model>/session/<id>/get``          state summary
``<p>/<model>/session/<id>/delete``       delete
========================================  =======================================

Query payloads and replies are the same msgpack messages as the HTTP bodies.  A
failure is sent with ``query.reply_err`` and carries the same error body as HTTP.
Several servers of one model are replicas: their ``offer`` and replica-addressed
session keys are in :mod:`rnrdp_client.replicas`.

API keys
========

A server started with ``--api-keys`` wants a key on every request but health: over HTTP
the header ``Authorization: Bearer KEY``, over Zenoh the query *attachment*, the msgpack
map ``{"api_key": KEY}`` (:data:`ATTACHMENT_KEY`; at most :data:`MAX_ATTACHMENT_BYTES`).

Errors
======

Every error reply, on both transports, is ``{"error": {"status": int, "code": str,
"message": str}}``; ``status`` is the HTTP status (also used on Zenoh) and ``code`` one of
:data:`ERROR_CODES`.
"""

from __future__ import annotations

import string

DEFAULT_PREFIX = "rnrdp"

# Session ids and model names travel in URLs and key expressions: keep them to a safe set,
# and not dots alone: "." and ".." are path segments that a normalising proxy (deploy/'s
# nginx) resolves away, so it could never route such an id.  The patterns (OpenAPI, and
# pydantic's regex engine, which has no look-ahead) say "some non-dot"; the length, at
# most 128 (64), is valid_id's (valid_name's).
ID_PATTERN = r"^\.{0,127}[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,127}$"
NAME_PATTERN = r"^\.{0,63}[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}$"
_SAFE_CHARS = string.ascii_letters + string.digits + "_.-"

MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
JSON_TYPES = ("application/json",)

# code -> (HTTP status, meaning)
ERROR_CODES: dict[str, tuple[int, str]] = {
    "malformed_body": (400, "the body is not a valid msgpack/JSON message or not a map"),
    "malformed_request": (400, "the HTTP request head could not be parsed"),
    "unauthorized": (401, "the API key is missing or unknown (the server runs with --api-keys)"),
    "invalid_request": (422, "a field is missing, unknown, or has the wrong type"),
    "invalid_obs": (422, "the observation has the wrong shape or dtype, or holds NaN/Inf"),
    "invalid_id": (422, "a session id or model name outside [A-Za-z0-9_.-]"),
    "model_required": (400, "several models are served: the request must name one"),
    "unknown_model": (404, "no model of that name is served"),
    "unknown_session": (404, "the server holds no session of that id (never created, deleted, or the server restarted)"),
    "session_evicted": (410, "the session was evicted after being idle longer than the TTL"),
    "session_busy": (409, "another request of the same session is in flight"),
    "session_conflict": (409, "the session exists with another model or seed, or already exists on create"),
    "body_timeout": (408, "the body did not arrive within the server's body-read timeout"),
    "body_too_large": (413, "the body is larger than the server's limit"),
    "unsupported_media_type": (415, "Content-Type is neither msgpack nor JSON"),
    "too_many_sessions": (429, "the server holds its maximum number of sessions"),
    "not_found": (404, "no such route"),
    "method_not_allowed": (405, "the route does not take this method"),
    "internal_error": (500, "the model failed on this request"),
    "shutting_down": (503, "the server is stopping"),
    "session_moving": (503, "the session is being handed to another replica; retry shortly"),
    "session_moved": (503, "the session lives on another replica now (named in the error's replica_id); retry there"),
}

# The Zenoh query attachment that carries an API key: {ATTACHMENT_KEY: KEY}, msgpack.
ATTACHMENT_KEY = "api_key"
MAX_ATTACHMENT_BYTES = 4096

# Codes after which the session is gone and must be re-created (SessionLost in the client).
LOST_CODES = ("unknown_session", "session_evicted")


def _in_safe_set(s: object, max_len: int) -> bool:
    # str.strip instead of the regex: a few times cheaper on the per-act path, and no "$"
    # that would let a trailing newline through
    return isinstance(s, str) and 0 < len(s) <= max_len and not s.strip(_SAFE_CHARS) and bool(s.strip("."))


def valid_id(s: object) -> bool:
    """Whether ``s`` matches :data:`ID_PATTERN` and has at most 128 characters."""
    return _in_safe_set(s, 128)


def valid_name(s: object) -> bool:
    """Whether ``s`` matches :data:`NAME_PATTERN` and has at most 64 characters."""
    return _in_safe_set(s, 64)


def id_refusal(s: object, what: str = "session id", max_len: int = 128) -> str:
    """The message refusing ``s`` as a session id (``what="model name", max_len=64``: as a
    model name)."""
    if isinstance(s, str) and s and not s.strip("."):
        return (f"{what} {s!r} is only dots, which a normalising proxy resolves as a path segment and "
                f"cannot route; use at least one of [A-Za-z0-9_-]")
    return f"{what} {s!r} must be 1 to {max_len} of [A-Za-z0-9_.-], not dots alone"


def error_body(code: str, message: str, status: int | None = None, moved_to: str | None = None) -> dict:
    """The error reply; ``moved_to`` (``session_moved`` only): the replica that holds the
    session now."""
    err = {"status": status if status is not None else ERROR_CODES[code][0], "code": code, "message": message}
    if moved_to is not None:
        err["moved_to"] = moved_to
    return {"error": err}


# -- Zenoh keys ----------------------------------------------------------------------------
def key_models(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/models"


def key_healthz(prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/healthz"


def key_metadata(model: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/{model}/metadata"


def key_create(model: str, prefix: str = DEFAULT_PREFIX) -> str:
    return f"{prefix}/{model}/session/create"


def key_session(model: str, session_id: str, op: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``op`` is one of ``act``, ``reset``, ``get``, ``delete``."""
    return f"{prefix}/{model}/session/{session_id}/{op}"


SESSION_OPS = ("act", "reset", "get", "delete")
