"""Exceptions of the client library, mapped from the server's error codes."""

from __future__ import annotations

from rnrdp_client.protocol import LOST_CODES


class RnrdpError(Exception):
    """Base class of every error the client raises."""


class ClientClosed(RnrdpError):
    """The PolicyClient was closed (its session deleted): make a new one to go on."""


class ServerUnavailable(RnrdpError):
    """The server could not be reached (connection refused, timeout, no Zenoh queryable)."""

    def __init__(self, url: str, reason: str, code: str | None = None):
        super().__init__(f"policy server {url} unavailable: {reason}")
        self.url = url
        self.reason = reason
        self.code = code  # the server's error code when it said so (shutting_down, session_moving, ...)


class SessionMoved(ServerUnavailable):
    """The replica asked is draining and handed the session to replica ``moved_to``: the
    same request goes there (the client does it, without re-creating the session)."""

    def __init__(self, url: str, reason: str, moved_to: str):
        super().__init__(url, reason, "session_moved")
        self.moved_to = moved_to


class ServerReplyError(RnrdpError):
    """An error reply of the server: ``status`` (HTTP-style), ``code``, ``message``."""

    def __init__(self, status: int, code: str, message: str, url: str | None = None):
        super().__init__(f"[{status} {code}] {message}")
        self.status = status
        self.code = code
        self.message = message
        self.url = url


class BadRequest(ServerReplyError):
    """The server refused the request (4xx); its message names the problem."""


class Unauthorized(BadRequest):
    """The server runs with API keys and refused this client's (missing or unknown) key."""


class ModelNotFound(BadRequest):
    """No such model is served (or several are and none was named)."""


class SessionBusy(BadRequest):
    """Another request of this session is in flight (acts are never interleaved)."""


class SessionLost(ServerReplyError):
    """The server no longer holds the session: evicted after its idle TTL
    (``reason == "session_evicted"``) or unknown, e.g. after a server restart
    (``reason == "unknown_session"``).  Recoverable: create the session again
    (``PolicyClient(..., auto_recover=True)`` does it and re-ladders on the current obs)."""

    @property
    def reason(self) -> str:
        return self.code


class ServerError(ServerReplyError):
    """The server failed (5xx)."""


def from_reply(status: int, code: str | None, message: str, url: str | None = None,
               moved_to: str | None = None) -> ServerReplyError:
    code = code or f"http_{status}"
    if code == "session_moved" and isinstance(moved_to, str):
        return SessionMoved(url or "", f"[{status} {code}] {message}", moved_to)  # type: ignore[return-value]
    if code in ("shutting_down", "session_moving", "session_moved"):
        # the server is going away, or the session is on its way to another: retried as an outage
        return ServerUnavailable(url or "", f"[{status} {code}] {message}", code)  # type: ignore[return-value]
    if code in LOST_CODES:
        return SessionLost(status, code, message, url)
    if code == "unauthorized":
        return Unauthorized(status, code, message, url)
    if code in ("unknown_model", "model_required"):
        return ModelNotFound(status, code, message, url)
    if code == "session_busy":
        return SessionBusy(status, code, message, url)
    if status >= 500:
        return ServerError(status, code, message, url)
    return BadRequest(status, code, message, url)
