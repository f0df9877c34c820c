"""Reading an HTTP request body within its limits: at most ``--max-body-bytes``, within
``--body-timeout-s``, an oversized one refused at once (413) without reading it.

What is left of a refused body is discarded below the app, by the connection's protocol
(:mod:`rnrdp_server.http_conn`), which marks the requests it can do that for.
"""

from __future__ import annotations

import asyncio
import contextlib

from rnrdp_server.errors import ApiError


def _too_large(n: int, limit: int, close: bool, at_least: bool = False) -> ApiError:
    what = f"more than {limit}" if at_least else str(n)
    err = ApiError("body_too_large", f"body of {what} bytes exceeds the limit of {limit} bytes (--max-body-bytes)")
    err.close = close
    return err


def _content_length(value: str | None) -> int | None:
    if value is None:
        return None
    v = value.strip()
    if not v.isdigit():
        raise ApiError("malformed_body", f"bad Content-Length {value!r}")
    return int(v)


# An oversized body is never read by the app: the 413 goes out at once.  Its remainder, up
# to DRAIN_FACTOR x the limit, is discarded by the connection's protocol
# (rnrdp_server.http_conn), which puts DRAIN_SCOPE_KEY in the scope of the requests it
# can do that for; without it (another protocol, an in-process client) any oversized
# body closes the connection.
DRAIN_FACTOR = 4
DRAIN_SCOPE_KEY = "rnrdp.drains"


async def read_limited(
    chunks, content_length: str | None, limit: int, timeout_s: float | None = None, drains: bool = False
) -> bytes:
    """The body from the async iterator ``chunks``, at most ``limit`` bytes, within
    ``timeout_s`` seconds (``None``: no deadline).

    Too large: ``ApiError(body_too_large)``, raised at once (a declared Content-Length over
    the limit before any body byte is read), never waiting for the rest of the body.  With
    ``drains`` (the connection's protocol discards an unread remainder, within the body
    deadline and DRAIN_FACTOR x limit bytes) the connection stays usable after the 413
    when the declared length is at most DRAIN_FACTOR x limit, or a body without a length
    passes the limit; otherwise ``err.close = True`` and it is closed.  Not all there in
    time: ``ApiError(body_timeout)``, 408, and the connection is closed (what is left of
    the body may never come).
    """
    declared = _content_length(content_length)
    if declared is not None and declared > limit:
        raise _too_large(declared, limit, close=not drains or declared > DRAIN_FACTOR * limit)
    parts, n = [], 0
    try:
        async with asyncio.timeout(timeout_s) if timeout_s is not None else contextlib.nullcontext():
            async for chunk in chunks:
                n += len(chunk)
                if n > limit:
                    break
                parts.append(chunk)
    except TimeoutError:
        err = ApiError(
            "body_timeout", f"the body did not arrive within {timeout_s:g} s (--body-timeout-s; {n} bytes came)"
        )
        err.close = True
        raise err from None
    if n > limit:  # only a body without a Content-Length gets here (the parser holds others to it)
        raise _too_large(n, limit, close=not drains, at_least=declared is None)
    return parts[0] if len(parts) == 1 else b"".join(parts)


async def _asgi_chunks(receive):
    while True:
        msg = await receive()
        if msg["type"] == "http.disconnect":
            raise ApiError("malformed_body", "client disconnected before sending the whole body")
        chunk = msg.get("body", b"")
        if chunk:
            yield chunk
        if not msg.get("more_body", False):
            return
