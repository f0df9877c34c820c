"""A deadline on every HTTP request head, below the ASGI app.

uvicorn times out idle kept-alive connections only: a connection that never sends a
complete request head (nothing at all, or headers trickled a byte at a time) is held for
ever, one file descriptor and one protocol object each.  :func:`head_timeout_protocol`
gives uvicorn's httptools protocol a timer, armed when the connection opens and when a
request's first byte arrives, disarmed when its head is complete; on expiry the
connection is closed (no reply: the request has no method or path to answer yet).  The
body then has its own deadline in :func:`rnrdp_server.http_app.read_limited`.
"""

from __future__ import annotations

import asyncio
import logging

log = logging.getLogger("rnrdp_server.http")


def head_timeout_protocol(timeout_s: float):
    """A uvicorn ``http`` protocol class whose request heads must arrive within
    ``timeout_s``; ``"auto"`` (uvicorn's choice, no such deadline) without httptools."""
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    except ImportError:
        log.warning("httptools is not installed: request heads have no deadline (pip install httptools)")
        return "auto"

    class HeadTimeoutProtocol(HttpToolsProtocol):
        _head_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            if self._head_timer is None:  # the next request on a kept-alive connection
                self._arm()

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _arm(self) -> None:
            self._head_timer = self.loop.call_later(timeout_s, self._head_timed_out)

        def _disarm(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if not self.transport.is_closing():
                self.transport.close()

    return HeadTimeoutProtocol
