"""The lean HTTP/1.1 connection against a real stdlib HTTP server that frames its
responses in every way HTTP/1.1 allows (and one that is not HTTP at all)."""

from __future__ import annotations

import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from rnrdp_client.http11 import ConnectionClosed, Http11Connection, ProtocolError

BODY = bytes(range(256)) * 40  # 10 KiB, every byte value


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *a):  # quiet
        pass

    def _body_in(self) -> bytes:
        n = int(self.headers.get("Content-Length", 0))
        return self.rfile.read(n)

    def do_POST(self):
        got = self._body_in()
        if self.path == "/echo":
            self.send_response(200)
            self.send_header("Content-Type", "application/msgpack")
            self.send_header("Content-Length", str(len(got)))
            self.end_headers()
            self.wfile.write(got)
        elif self.path == "/continue":  # an interim 100 before the final response
            self.wfile.write(b"HTTP/1.1 100 Continue\r\n\r\n")
            self.send_response(201)
            self.send_header("Content-Length", "2")
            self.end_headers()
            self.wfile.write(b"ok")
        self.wfile.flush()

    def do_GET(self):
        if self.path == "/chunked":
            self.send_response(200)
            self.send_header("Transfer-Encoding", "chunked")
            self.send_header("X-Multi", "a")
            self.send_header("X-Multi", "b")
            self.end_headers()
            for i in range(0, len(BODY), 3000):
                part = BODY[i : i + 3000]
                self.wfile.write(f"{len(part):x};ext=1\r\n".encode() + part + b"\r\n")
            self.wfile.write(b"0\r\nX-Trailer: t\r\n\r\n")
        elif self.path == "/close":  # no length: the body runs to the end of the connection
            self.send_response(200)
            self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(BODY)
            self.close_connection = True
        elif self.path == "/nocontent":
            self.send_response(204)
            self.end_headers()
        elif self.path == "/garbage":
            self.wfile.write(b"SSH-2.0-OpenSSH_9.2\r\n\r\n")
            self.close_connection = True
        elif self.path == "/hangup":
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
        self.wfile.flush()

    def do_HEAD(self):
        self.send_response(200)
        self.send_header("Content-Length", str(len(BODY)))  # a HEAD reply has no body all the same
        self.end_headers()


@pytest.fixture(scope="module")
def http_server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv.server_address[1]
    srv.shutdown()
    srv.server_close()


def test_keep_alive_and_every_framing(http_server):
    c = Http11Connection("127.0.0.1", http_server, 5.0)
    try:
        first = c.sock
        r = c.request("POST", "/echo", BODY, {"Content-Type": "application/msgpack"})
        assert (r.status, r.body, r.header("Content-Type"), r.will_close) == (200, BODY, "application/msgpack", False)
        r = c.request("GET", "/chunked", None, {})
        assert r.status == 200 and r.body == BODY and r.header("x-multi") == "a, b"
        r = c.request("POST", "/continue", b"x", {})
        assert (r.status, r.body) == (201, b"ok")
        r = c.request("HEAD", "/anything", None, {})
        assert r.status == 200 and r.body == b""
        r = c.request("GET", "/nocontent", None, {})
        assert (r.status, r.body) == (204, b"")
        r = c.request("POST", "/echo", b"", {})  # an empty body still says Content-Length: 0
        assert (r.status, r.body) == (200, b"")
        assert c.sock is first  # every one of those over the same kept-alive connection
        r = c.request("GET", "/close", None, {})
        assert r.status == 200 and r.body == BODY and r.will_close and c.sock is None
    finally:
        c.close()


def test_not_http_and_hangups_are_errors(http_server):
    c = Http11Connection("127.0.0.1", http_server, 5.0)
    with pytest.raises(ProtocolError, match="not an HTTP status line"):
        c.request("GET", "/garbage", None, {})
    c.close()
    c = Http11Connection("127.0.0.1", http_server, 5.0)
    with pytest.raises(ConnectionClosed):
        c.request("GET", "/hangup", None, {})
    c.close()
    with pytest.raises(ConnectionClosed):
        c.request("GET", "/echo", None, {})


def test_timeout_is_socket_timeout():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        c = Http11Connection("127.0.0.1", s.getsockname()[1], 0.3)
        with pytest.raises(socket.timeout):
            c.request("GET", "/", None, {})
        c.close()
    finally:
        s.close()
