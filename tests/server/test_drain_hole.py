"""Oversized bodies on a real ``rnrdp-serve``: the 413 goes out at once, before any body
byte, and the connection is then held no longer than ``--body-timeout-s`` however the rest
of the body comes (never, trickled, or whole), so many such sockets cannot exhaust the
server's file descriptors.  A body declared up to 4x the limit and sent whole leaves its
connection usable; beyond that the connection is closed at once.

A watched session acts before, during and after, and must get exactly the actions it would
have got without them.
"""

from __future__ import annotations

import http.client
import os
import selectors
import socket
import threading
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

import pytest

from rnrdp_server.testing import ServerProcess


LIMIT = 8192
BODY_TIMEOUT_S = 1.0
AT_ONCE_S = 0.5  # "at once": well inside the body deadline, which would give a 408
SLACK_S = 2.0  # what a loaded 2-core machine may add to a deadline
HEAD = "POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n{length}\r\n"


@pytest.fixture(scope="module")
def drainable(ckpts):
    srv = ServerProcess(
        [
            "--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0",
            "--max-body-bytes", str(LIMIT), "--body-timeout-s", str(BODY_TIMEOUT_S), "--torch-threads", "1",
        ]
    ).start()
    yield srv
    assert srv.stop() == 0, srv.log_tail()


@pytest.fixture(scope="module")
def watched(drainable, bystander):
    """``watched()``: the watched session's next act equals the in-process policy's."""
    v = bystander(drainable.http, 96, 40)
    yield v.check
    v.pc.close()


def open_fds(srv: ServerProcess) -> int:
    return len(os.listdir(f"/proc/{srv.proc.pid}/fd"))


class PeakFds:
    """The most descriptors the server held while the block ran, sampled every 10 ms: one
    count after the opening loop can miss connections already answered and closed."""

    def __init__(self, srv: ServerProcess):
        self.srv, self.peak, self._stop = srv, 0, threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, open_fds(self.srv))
            self._stop.wait(0.01)

    def __enter__(self) -> "PeakFds":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, open_fds(self.srv))


def fds_settle(srv: ServerProcess, at_most: int, within_s: float) -> int:
    deadline = time.monotonic() + within_s
    while (n := open_fds(srv)) > at_most and time.monotonic() < deadline:
        time.sleep(0.1)
    return n


@dataclass
class Conn:
    kind: str
    sock: socket.socket
    sent: float  # when its head (and whatever body it sends at first) went out
    data: bytes = b""
    replied: float | None = None
    closed: float | None = None


def _open(base: str, kind: str, length: str, first_body: bytes = b"", path: str = "/session/big/act") -> Conn:
    u = urlsplit(base)
    s = socket.create_connection((u.hostname, u.port), timeout=30)
    s.sendall(HEAD.format(path=path, length=length).encode() + first_body)
    return Conn(kind, s, time.monotonic())


def _chunk(data: bytes) -> bytes:
    return b"%x\r\n" % len(data) + data + b"\r\n"


class Follower:
    """Reads every connection added until the server closes it, noting when its reply head
    and its end came; :meth:`poll` between other work, so no reply waits for it."""

    def __init__(self):
        self.sel = selectors.DefaultSelector()

    def add(self, c: Conn) -> Conn:
        c.sock.setblocking(False)
        self.sel.register(c.sock, selectors.EVENT_READ, c)
        self.poll(0)
        return c

    def poll(self, timeout: float) -> None:
        for key, _ in self.sel.select(timeout=timeout):
            c: Conn = key.data
            try:
                chunk = c.sock.recv(65536)
            except ConnectionResetError:  # closed with our trickled bytes unread
                chunk = b""
            now = time.monotonic()
            c.data += chunk
            if c.replied is None and b"\r\n\r\n" in c.data:
                c.replied = now
            if not chunk:
                c.closed = now
                self.sel.unregister(c.sock)

    def until_all_closed(self, within_s: float) -> None:
        deadline = time.monotonic() + within_s
        while self.sel.get_map() and time.monotonic() < deadline:
            self.poll(0.05)
        self.sel.close()


def _follow(conns: list[Conn], within_s: float) -> None:
    f = Follower()
    for c in conns:
        f.add(c)
    f.until_all_closed(within_s)


def _trickle(conns: list[Conn]) -> threading.Event:
    """A byte to each of ``conns`` every 0.2 s from a thread, until the event is set."""
    stop = threading.Event()

    def run():
        while not stop.wait(0.2):
            for c in conns:
                try:
                    c.sock.send(b"\0")
                except OSError:  # closed by the server, or a full buffer: either way, fine
                    pass

    threading.Thread(target=run, daemon=True).start()
    return stop


def test_hundreds_of_oversized_bodies_get_413_at_once_and_are_all_closed(drainable, watched):
    watched()
    baseline = open_fds(drainable)
    f = Follower()
    trickled = [f.add(_open(drainable.http, "trickled 2x", f"Content-Length: {2 * LIMIT}\r\n", b"\0" * 10))
                for _ in range(50)]
    stop = _trickle(trickled)
    everyone = list(trickled)
    try:
        with PeakFds(drainable) as fds:
            for kind, n in (("silent 2x", 2 * LIMIT), ("silent 4x", 4 * LIMIT)):
                everyone += [f.add(_open(drainable.http, kind, f"Content-Length: {n}\r\n")) for _ in range(200)]
            for path in ("/session/big/act", "/session"):
                everyone += [f.add(_open(drainable.http, "chunked", "Transfer-Encoding: chunked\r\n",
                                         _chunk(b"\0" * (LIMIT + 1)), path=path)) for _ in range(10)]
        peak = fds.peak
        watched()  # served meanwhile
        f.until_all_closed(within_s=BODY_TIMEOUT_S + SLACK_S + 10)
    finally:
        stop.set()
        for c in everyone:
            c.sock.close()
    assert peak >= baseline + 100, (baseline, peak)  # they were held open at first: the count sees them
    for c in everyone:
        assert c.data.startswith(b"HTTP/1.1 413"), (c.kind, c.data[:200])
        assert b"body_too_large" in c.data and b"connection: close" not in c.data.lower(), (c.kind, c.data[:300])
        assert c.replied - c.sent < AT_ONCE_S, (c.kind, c.replied - c.sent)
        assert c.closed is not None and c.closed - c.sent < BODY_TIMEOUT_S + SLACK_S, (c.kind, c.closed and c.closed - c.sent)
    n = fds_settle(drainable, baseline + 3, within_s=5)
    assert n <= baseline + 3, (baseline, n)
    watched()


@pytest.mark.parametrize("path", ["/session/ka/act", "/session"])  # the act fast path and a FastAPI route
@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_whole_oversized_body_leaves_the_connection_usable(drainable, watched, path, chunked):
    u = urlsplit(drainable.http)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    body = b"\0" * (2 * LIMIT)
    try:
        for _ in range(3):
            conn.request("POST", path, body=iter([body[:LIMIT], body[LIMIT:]]) if chunked else body,
                         headers={"Content-Type": "application/msgpack", "Accept": "application/json"})
            r = conn.getresponse()
            assert r.status == 413 and b"body_too_large" in r.read() and not r.will_close
            sock = conn.sock
            conn.request("GET", "/healthz")
            r = conn.getresponse()
            assert r.status == 200 and r.read() and conn.sock is sock  # the same connection
    finally:
        conn.close()
    watched()


def _read_all(c: Conn, within_s: float) -> None:
    _follow([c], within_s)
    c.sock.close()


def test_beyond_four_times_the_limit_is_413_and_closed_at_once(drainable, watched):
    c = _open(drainable.http, "4x + 1", f"Content-Length: {4 * LIMIT + 1}\r\n")
    _read_all(c, within_s=BODY_TIMEOUT_S + SLACK_S + 5)
    assert c.data.startswith(b"HTTP/1.1 413") and b"connection: close" in c.data.lower(), c.data[:300]
    assert c.closed - c.sent < AT_ONCE_S, c.closed - c.sent
    watched()


def test_an_oversized_body_expecting_100_continue_is_closed_at_once(drainable, watched):
    """Its client may never send the body after a final reply, and whatever it sends next
    would be taken for that body: no keeping the connection."""
    c = _open(drainable.http, "expect", f"Content-Length: {2 * LIMIT}\r\nExpect: 100-continue\r\n")
    _read_all(c, within_s=BODY_TIMEOUT_S + SLACK_S + 5)
    assert c.data.startswith(b"HTTP/1.1 413") and b"connection: close" in c.data.lower(), c.data[:300]
    assert b"100 Continue" not in c.data
    assert c.closed - c.sent < AT_ONCE_S, c.closed - c.sent
    watched()


def test_a_remainder_over_the_drain_budget_is_cut_off(drainable, watched):
    """A body without a length is discarded up to 4x the limit, then the connection goes."""
    c = _open(drainable.http, "chunked, endless", "Transfer-Encoding: chunked\r\n", _chunk(b"\0" * (LIMIT + 1)))
    t0 = time.monotonic()
    try:
        for _ in range(8):  # 8 x LIMIT in all, sent at once: well past the budget, well within the deadline
            c.sock.sendall(_chunk(b"\0" * LIMIT))
    except OSError:  # the server closed while we were sending: what this test wants
        pass
    _read_all(c, within_s=BODY_TIMEOUT_S + SLACK_S + 5)
    assert c.data.startswith(b"HTTP/1.1 413") or c.data == b"", c.data[:200]  # (b"": the reply lost to the reset)
    assert c.closed is not None and c.closed - t0 < BODY_TIMEOUT_S * 0.9, c.closed - t0
    watched()
