"""Deadlines on every wait for an HTTP client, below the ASGI app.

uvicorn times out idle kept-alive connections only, and only until the next byte: a
connection that never sends a complete request head (nothing at all, or headers trickled a
byte at a time) is held for ever, and so is the unread rest of a body the app has already
answered (a 413 to an oversized one), silent or trickled.  :func:`bounded_protocol` gives
uvicorn's httptools protocol

- a head deadline, armed when the connection opens and when a request's first byte
  arrives, disarmed when its head is complete; on expiry the connection is closed (no
  reply: the request has no method or path to answer yet);
- a drain deadline and budget: when a reply is complete before its request's body is
  (:func:`rnrdp_server.http_body.read_limited` answers an oversized body with 413 at
  once), uvicorn keeps parsing and discarding the rest so that the connection stays
  usable; that rest must end within the same ``timeout_s`` and within ``DRAIN_FACTOR x
  max_body_bytes`` body bytes, or the connection is closed.  Only then does the app keep
  such a connection open (the protocol marks the requests it drains with
  ``DRAIN_SCOPE_KEY``; a request expecting ``100-continue`` is not marked, as its client
  may never send the body);
- malformed heads answered with the API's JSON error (400 ``malformed_request``,
  ``connection: close``) instead of plain text, and the library's warning about them
  (and about unsupported upgrades) logged at most once per :data:`THROTTLE_S`, naming how
  many were held back.

The body itself has its deadline in :func:`~rnrdp_server.http_body.read_limited`.  Without
httptools, uvicorn's own protocol (``"auto"``) has none of this: the app then closes the
connection after any oversized body, and heads have no deadline.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time

from rnrdp_client.protocol import error_body
from rnrdp_server.http_body import DRAIN_FACTOR, DRAIN_SCOPE_KEY

log = logging.getLogger("rnrdp_server.http")

THROTTLE_S = 10.0
# uvicorn's warnings that a client can cause once per request (matched by their start)
THROTTLED = ("Invalid HTTP request", "Unsupported upgrade request", "No supported WebSocket library")


class Throttle(logging.Filter):
    """Lets each of the messages starting with one of ``prefixes`` through at most once per
    ``every_s``; the one let through says how many were held back since the last."""

    def __init__(self, prefixes: tuple[str, ...] = THROTTLED, every_s: float = THROTTLE_S):
        super().__init__()
        self.prefixes = prefixes
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.msg
        if not isinstance(msg, str) or not msg.startswith(self.prefixes):
            return True
        now = time.monotonic()
        last = self._last.get(msg)
        if last is not None and now - last < self.every_s:
            self._held[msg] = self._held.get(msg, 0) + 1
            return False
        self._last[msg] = now
        held = self._held.pop(msg, 0)
        if held:
            record.msg = f"{msg} ({held} more like it since the last such line, not logged: at most one per {self.every_s:g} s)"
        return True


def install_throttle(logger: logging.Logger) -> None:
    if not any(isinstance(f, Throttle) for f in logger.filters):
        logger.addFilter(Throttle())


def malformed_reply(msg: str, default_headers=()) -> bytes:
    """The raw HTTP reply to a request head the parser refused (``msg``: its complaint)."""
    body = json.dumps(
        error_body("malformed_request", f"the HTTP request could not be parsed ({msg.rstrip('.')}); nothing was done")
    ).encode()
    head = [b"HTTP/1.1 400 Bad Request\r\n"]
    head += [name + b": " + value + b"\r\n" for name, value in default_headers]
    head += [b"content-type: application/json\r\n", b"content-length: %d\r\n" % len(body), b"connection: close\r\n\r\n"]
    return b"".join(head) + body


def bounded_protocol(timeout_s: float, max_body_bytes: int | None = None):
    """A uvicorn ``http`` protocol class: request heads, and the rest of an answered body,
    must arrive within ``timeout_s``; that rest is at most ``DRAIN_FACTOR x
    max_body_bytes`` (``None``: no byte budget).  ``"auto"`` (uvicorn's choice, none of
    these bounds; the app then closes after any oversized body) without httptools."""
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    except ImportError:
        log.warning("httptools is not installed: request heads have no deadline (pip install httptools)")
        return "auto"
    budget = None if max_body_bytes is None else DRAIN_FACTOR * max_body_bytes
    install_throttle(logging.getLogger("uvicorn.error"))

    class BoundedProtocol(HttpToolsProtocol):
        _head_timer: asyncio.TimerHandle | None = None
        _drain_timer: asyncio.TimerHandle | None = None
        _body_bytes = 0  # of the current request, read or discarded

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._head_timer = self._later(self._head_timer)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            # a request is under way: not idle, whatever timer the last drain left
            self._unset_keepalive_if_required()
            self._body_bytes = 0
            if self._head_timer is None:  # the next request on a kept-alive connection
                self._head_timer = self._later(None)

        def on_headers_complete(self) -> None:
            self._head_timer = _cancel(self._head_timer)
            if not self.expect_100_continue:
                self.scope[DRAIN_SCOPE_KEY] = True  # type: ignore[literal-required]
            super().on_headers_complete()

        def on_body(self, body: bytes) -> None:
            self._body_bytes += len(body)
            super().on_body(body)
            if self._drain_timer is not None and self._over_budget():
                self._close()

        def on_response_complete(self) -> None:
            cycle = self.cycle
            super().on_response_complete()
            if cycle is self.cycle and cycle.more_body and not self.transport.is_closing():
                # answered before its body ended: uvicorn discards the rest, within bounds
                if self._over_budget():
                    self._close()
                else:
                    self._drain_timer = self._later(self._drain_timer)

        def on_message_complete(self) -> None:
            drained = self._drain_timer is not None
            super().on_message_complete()
            if drained:
                self._drain_timer = _cancel(self._drain_timer)
                if not self.transport.is_closing():  # idle now: uvicorn's keep-alive deadline
                    self.timeout_keep_alive_task = self.loop.call_later(
                        self.timeout_keep_alive, self.timeout_keep_alive_handler
                    )

        def connection_lost(self, exc) -> None:
            self._head_timer = _cancel(self._head_timer)
            self._drain_timer = _cancel(self._drain_timer)
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:
            self.transport.write(malformed_reply(msg, self.server_state.default_headers))
            self.transport.close()

        def _over_budget(self) -> bool:
            return budget is not None and self._body_bytes > budget

        def _later(self, old: asyncio.TimerHandle | None) -> asyncio.TimerHandle:
            _cancel(old)
            return self.loop.call_later(timeout_s, self._close)

        def _close(self) -> None:
            self._head_timer = _cancel(self._head_timer)
            self._drain_timer = _cancel(self._drain_timer)
            if not self.transport.is_closing():
                self.transport.close()

    return BoundedProtocol


def _cancel(timer: asyncio.TimerHandle | None) -> None:
    if timer is not None:
        timer.cancel()


head_timeout_protocol = bounded_protocol  # the earlier name
