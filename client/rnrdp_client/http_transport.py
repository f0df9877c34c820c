"""``HttpTransport``: the client's requests over one kept-alive HTTP/1.1 connection.

Plain HTTP goes through the lean :mod:`rnrdp_client.http11` (about 0.13 ms less per
request than ``http.client``); https through ``http.client``.  A connection the server
closed meanwhile is replaced once per request; every other failure to get a reply is a
:class:`~rnrdp_client.errors.ServerUnavailable`, and an error reply is the matching
:class:`~rnrdp_client.errors.ServerReplyError`.
"""

from __future__ import annotations

import http.client
import socket
from typing import Any
from urllib.parse import urlsplit

from rnrdp_client import wire
from rnrdp_client.errors import RnrdpError, ServerReplyError, ServerUnavailable, from_reply
from rnrdp_client.http11 import ConnectionClosed, Http11Connection, Response
from rnrdp_client.polling import Poll, check_wait, poll_readable
from rnrdp_client.replicas import merge_models

__all__ = ["HttpTransport"]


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
        return from_reply(int(err.get("status", status)), err.get("code"), str(err.get("message", "")), url,
                          err.get("moved_to"))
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
    """Requests over one kept-alive HTTP/1.1 connection (reconnects when it drops).

    Implements :class:`~rnrdp_client.transport.Transport`.  ``replica`` stays ``None``:
    over HTTP a proxy routes by the session id, so the client need not know the replica.
    """

    _HEADERS = {"Content-Type": wire.MSGPACK, "Accept": wire.MSGPACK}
    replica: str | None = None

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
        self.wait = "block" if self.https else check_wait(wait)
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
        """The decoded reply to ``method path`` with body ``msg`` (msgpack; ``None``: no body)."""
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
                    with Poll(self.wait, self.timeout_s) as poll:
                        if poll.seconds and not poll_readable(conn.sock, poll.seconds) and self.wait == "spin":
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

    # -- the Transport protocol ----------------------------------------------------------
    def place(self, model: str) -> str | None:
        return None

    def locate(self, model: str, sid: str) -> str | None:
        """Over HTTP the proxy finds the session's replica: nothing to ask."""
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
