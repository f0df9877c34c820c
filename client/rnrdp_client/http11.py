"""A kept-alive HTTP/1.1 connection over a plain TCP socket: the part of HTTP the client
needs and no more.

Why not ``http.client``: it parses every response's headers with the ``email`` package,
which on loopback costs about 0.13 ms per request -- as much as the TCP round trip
itself.  This module writes a request in one ``sendall`` and parses the status line and
headers with a few byte-string splits.  It speaks what any HTTP/1.1 server or proxy may
send back: ``Content-Length`` or ``chunked`` bodies, bodies ended by closing the
connection, interim ``1xx`` responses, and ``Connection: close``.  TLS is left to
``http.client`` (see :class:`rnrdp_client.http_transport.HttpTransport`).
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

MAX_HEAD = 64 * 1024  # status line + headers
_RECV = 256 * 1024


class ConnectionClosed(ConnectionError):
    """The server closed the connection before a whole response arrived."""


class ProtocolError(ConnectionError):
    """The bytes that came back are not an HTTP/1.1 response."""


@dataclass
class Response:
    status: int
    headers: dict[str, str]  # lower-case names
    body: bytes
    will_close: bool  # the server closes the connection after this response

    def header(self, name: str) -> str | None:
        return self.headers.get(name.lower())


class Http11Connection:
    """One connection to ``host:port``; not thread-safe (the transport serialises calls).

    ``sock`` is exposed so a caller may poll it for the reply (``wait="auto"/"spin"``)."""

    def __init__(self, host: str, port: int, timeout_s: float):
        self.host = host
        self.port = port
        self._host_header = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
        self.sock: socket.socket | None = socket.create_connection((host, port), timeout=timeout_s)
        try:
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        self._buf = b""  # bytes received past the last response

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None

    def send(self, method: str, target: str, body: bytes | None, headers: dict[str, str]) -> None:
        """Write one request.  ``OSError`` (e.g. ``BrokenPipeError``) if the connection is gone."""
        if self.sock is None:
            raise ConnectionClosed("the connection is closed")
        lines = [f"{method} {target} HTTP/1.1", f"Host: {self._host_header}"]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        if body is not None or method in ("POST", "PUT", "PATCH"):
            lines.append(f"Content-Length: {len(body) if body else 0}")
        head = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")
        self.sock.sendall(head + body if body else head)

    def read_response(self, method: str) -> Response:
        """Read the next final response (interim 1xx ones are skipped)."""
        while True:
            status, headers, version = self._read_head()
            if 100 <= status < 200 and status != 101:
                continue
            break
        conn = headers.get("connection", "").lower()
        will_close = "close" in conn or (version == "HTTP/1.0" and "keep-alive" not in conn)
        if method == "HEAD" or status in (204, 304):
            body = b""
        elif "chunked" in headers.get("transfer-encoding", "").lower():
            body = self._read_chunked()
        elif "content-length" in headers:
            try:
                n = int(headers["content-length"])
            except ValueError:
                raise ProtocolError(f"bad Content-Length {headers['content-length']!r}") from None
            if n < 0:
                raise ProtocolError(f"bad Content-Length {n}")
            body = self._read_exact(n)
        else:  # the body runs to the end of the connection
            body = self._read_to_close()
            will_close = True
        if will_close:
            self.close()
        return Response(status, headers, body, will_close)

    def request(self, method: str, target: str, body: bytes | None, headers: dict[str, str]) -> Response:
        self.send(method, target, body, headers)
        return self.read_response(method)

    # -- reading ----------------------------------------------------------------------------
    def _recv(self) -> bytes:
        if self.sock is None:
            raise ConnectionClosed("the connection is closed")
        chunk = self.sock.recv(_RECV)
        if not chunk:
            raise ConnectionClosed("the server closed the connection")
        return chunk

    def _read_head(self) -> tuple[int, dict[str, str], str]:
        buf = self._buf
        while True:
            end = buf.find(b"\r\n\r\n")
            if end >= 0:
                break
            if len(buf) > MAX_HEAD:
                raise ProtocolError(f"response head longer than {MAX_HEAD} bytes")
            buf += self._recv()
        head, self._buf = buf[:end], buf[end + 4 :]
        lines = head.split(b"\r\n")
        parts = lines[0].split(None, 2)
        if len(parts) < 2 or not parts[0].startswith(b"HTTP/") or not parts[1].isdigit():
            raise ProtocolError(f"not an HTTP status line: {lines[0][:80]!r}")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(b":")
            if not sep:
                raise ProtocolError(f"malformed header line {line[:80]!r}")
            k = name.strip().lower().decode("latin-1")
            v = value.strip().decode("latin-1")
            headers[k] = f"{headers[k]}, {v}" if k in headers else v
        return int(parts[1]), headers, parts[0].decode("latin-1")

    def _read_exact(self, n: int) -> bytes:
        buf = self._buf
        if len(buf) < n:
            parts = [buf]
            have = len(buf)
            while have < n:
                chunk = self._recv()
                parts.append(chunk)
                have += len(chunk)
            buf = b"".join(parts)
        self._buf = buf[n:]
        return buf[:n]

    def _read_line(self) -> bytes:
        while True:
            i = self._buf.find(b"\r\n")
            if i >= 0:
                line, self._buf = self._buf[:i], self._buf[i + 2 :]
                return line
            if len(self._buf) > MAX_HEAD:
                raise ProtocolError("chunk size line too long")
            self._buf += self._recv()

    def _read_chunked(self) -> bytes:
        out = []
        while True:
            size_line = self._read_line().split(b";", 1)[0].strip()
            try:
                n = int(size_line, 16)
            except ValueError:
                raise ProtocolError(f"bad chunk size {size_line[:20]!r}") from None
            if n == 0:
                while self._read_line():  # trailers, up to the empty line
                    pass
                return b"".join(out)
            out.append(self._read_exact(n))
            if self._read_exact(2) != b"\r\n":
                raise ProtocolError("chunk not followed by CRLF")

    def _read_to_close(self) -> bytes:
        parts = [self._buf]
        self._buf = b""
        while True:
            try:
                parts.append(self._recv())
            except ConnectionClosed:
                return b"".join(parts)
