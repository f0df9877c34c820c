"""Bounded inputs on a real ``rnrdp-serve`` (HTTP and Zenoh): the nesting limit (422, not a
500 RecursionError), the Zenoh payload limit checked before decoding, the HTTP head and
body-read timeouts, and an OpenAPI schema that admits what this server accepts.

A watched session acts between the bad requests and must get exactly the actions it
would have got without them.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from urllib.parse import urlsplit

import numpy as np
import pytest

from rnrdp_client import PolicyClient, list_models, wire
from rnrdp_client.protocol import key_session
from rnrdp_server.testing import ServerProcess, free_port

LIMIT = 8192
BODY_TIMEOUT_S = 1.0
GOOD = np.zeros(5, np.float32)


@pytest.fixture(scope="module")
def bounded(ckpts):
    zport = free_port()
    srv = ServerProcess(
        [
            "--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0",
            "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
            "--max-body-bytes", str(LIMIT), "--body-timeout-s", str(BODY_TIMEOUT_S), "--torch-threads", "1",
        ]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    list_models(srv.zenoh)
    yield srv
    assert srv.stop() == 0, srv.log_tail()


@pytest.fixture(scope="module")
def watched(bounded, bystander):
    """``watched()``: the watched session's next act equals the in-process policy's."""
    v = bystander(bounded.http, 91, 60)
    yield v.check
    v.pc.close()


@pytest.fixture(scope="module")
def zs(bounded):
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    s = zenoh.open(make_config(connect=[bounded.zenoh[len("zenoh:"):]], multicast_scouting=False))
    yield s
    s.close()


def zget(zs, key: str, payload: bytes | None):
    for r in zs.get(key, payload=payload, timeout=20):
        if r.ok is not None:
            return True, wire.decode(r.ok.payload.to_bytes())
        return False, wire.decode(r.err.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


def nested_msgpack(depth: int) -> bytes:
    """An act body whose obs map carries an extra entry nested so that the whole message is
    ``depth`` levels deep (the body is level 1, obs level 2)."""
    inner = b"\x91" * (depth - 4) + b"\x90"  # fixarrays of one element, then an empty one
    return b"\x81\xa3obs\x82\xa5state" + wire.encode(GOOD) + b"\xa4deep\x91" + inner


def nested_json(depth: int) -> bytes:
    n = depth - 2
    return b'{"obs": {"state": [0, 0, 0, 0, 0], "deep": ' + b"[" * n + b"]" * n + b"}}"


def _post(base: str, path: str, body: bytes, ctype: str):
    import http.client

    u = urlsplit(base)
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    try:
        c.request("POST", path, body=body, headers={"Content-Type": ctype, "Accept": "application/json"})
        r = c.getresponse()
        return r.status, json.loads(r.read())
    finally:
        c.close()


def test_nesting_limit_is_422_over_http(bounded, watched, code_of):
    assert len(nested_msgpack(32)) < LIMIT
    for make, ctype in ((nested_msgpack, wire.MSGPACK), (nested_json, wire.JSON)):
        st, body = _post(bounded.http, "/session/nest-ok/act", make(32), ctype)  # at the limit: served
        assert st == 200, body
        for depth in (33, 1000, 4000):
            data = make(depth)
            if len(data) > LIMIT:
                continue
            st, body = _post(bounded.http, "/session/nest/act", data, ctype)
            assert st == 422 and code_of(body) == "invalid_request", (ctype, depth, body)
            assert "at most 32 levels" in body["error"]["message"]
        watched()
    # deeper than the C parser's own stack gives the same answer
    st, body = _post(bounded.http, "/session/nest/act", b"\x81\xa3obs" + b"\x91" * 5000 + b"\x90", wire.MSGPACK)
    assert st == 422 and code_of(body) == "invalid_request", body
    st, body = _post(bounded.http, "/session", b'{"obs": ' + b"[" * 4000 + b"]" * 4000 + b"}", wire.JSON)
    assert st == 422 and code_of(body) == "invalid_request", body
    watched()


def test_nesting_limit_is_422_over_zenoh(bounded, zs, watched, code_of):
    key = key_session("tiny-rnrdp", "znest", "act")
    ok, body = zget(zs, key, nested_msgpack(32))
    assert ok and body["step"] == 0
    for payload in (nested_msgpack(33), nested_msgpack(1000), b"\x81\xa3obs" + b"\x91" * 5000 + b"\x90"):
        ok, body = zget(zs, key, payload)
        assert not ok and body["error"]["status"] == 422 and code_of(body) == "invalid_request", body
    watched()


def test_zenoh_payload_limit_is_checked_before_decoding(bounded, zs, watched, code_of):
    key = key_session("tiny-rnrdp", "zbig", "act")
    # not msgpack at all: were it decoded first, this would be 400 malformed_body
    for n in (LIMIT + 1, 2_000_000):
        ok, body = zget(zs, key, b"\xc1" * n)
        assert not ok and body["error"]["status"] == 413 and code_of(body) == "body_too_large", body
        msg = body["error"]["message"]
        assert f"{n} bytes" in msg and f"limit of {LIMIT} bytes" in msg and "--max-body-bytes" in msg
    ok, body = zget(zs, key, b"\xc1" * LIMIT)  # at the limit: read, and refused for what it is
    assert not ok and code_of(body) == "malformed_body"
    with PolicyClient(bounded.zenoh, seed=4) as pc:
        assert pc.act(GOOD).shape == (3,)
    watched()


def _half_sent(base: str, path: str, body: bytes, send: int) -> socket.socket:
    u = urlsplit(base)
    s = socket.create_connection((u.hostname, u.port), timeout=30)
    s.sendall(
        f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\nContent-Length: {len(body)}\r\n\r\n".encode()
        + body[:send]
    )
    return s


def _trickle(s: socket.socket, data: bytes) -> threading.Event:
    """Send ``data`` a byte every 0.2 s from a thread; set the event to stop it."""
    stop = threading.Event()

    def run():
        for i in range(len(data)):
            if stop.wait(0.2):
                return
            try:
                s.sendall(data[i:i + 1])
            except OSError:
                return

    threading.Thread(target=run, daemon=True).start()
    return stop


def _read_until_closed(s: socket.socket) -> bytes:
    """What the server sent before it closed.  A server closing with unread bytes of ours
    in its buffer (a trickle still coming) resets the connection, which may drop its reply
    on our side: then what came before the reset."""
    data = b""
    while True:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            return data
        if not chunk:
            return data
        data += chunk


@pytest.mark.parametrize("path", ["/session/slow/act", "/session"])  # the act fast path and a FastAPI route
def test_half_sent_body_is_answered_408_and_closed(bounded, watched, path):
    body = wire.encode({"obs": GOOD, "seed": 1})
    t0 = time.monotonic()
    socks = [_half_sent(bounded.http, path, body, 5) for _ in range(20)]
    try:
        watched()  # the server serves everyone else meanwhile
        replies = [_read_until_closed(s) for s in socks]
        waited = time.monotonic() - t0
    finally:
        for s in socks:
            s.close()
    assert BODY_TIMEOUT_S * 0.9 <= waited < BODY_TIMEOUT_S + 20, waited
    for data in replies:
        assert data.startswith(b"HTTP/1.1 408"), data[:200]
        assert b"connection: close" in data.lower() and b"body_timeout" in data and b"--body-timeout-s" in data
    watched()


def test_a_trickled_body_is_cut_off_too(bounded):
    """A byte every 0.2 s never lets the deadline restart: the body as a whole must arrive in time."""
    body = wire.encode({"obs": GOOD})
    s = _half_sent(bounded.http, "/session/trickle/act", body, 1)
    stop = _trickle(s, body[1:-1])  # never the last byte
    t0 = time.monotonic()
    try:
        data = _read_until_closed(s)
    finally:
        stop.set()
        s.close()
    assert time.monotonic() - t0 < 20  # cut off, not held until the trickle ends
    assert data.startswith(b"HTTP/1.1 408") or data == b"", data[:200]  # (b"": the reply lost to the reset)


def _connect(base: str) -> socket.socket:
    u = urlsplit(base)
    return socket.create_connection((u.hostname, u.port), timeout=30)


def test_a_request_head_that_never_completes_is_closed(bounded, watched):
    """Nothing sent, half a head, or a head trickled a byte every 0.2 s: each connection is
    closed once the deadline passes, and everyone else is served meanwhile."""
    head = b"POST /session HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\nContent-Length: 1\r\n\r\n"
    t0 = time.monotonic()
    silent = [_connect(bounded.http) for _ in range(10)]
    halves = [_connect(bounded.http) for _ in range(10)]
    for s in halves:
        s.sendall(head[:30])
    trickled = _connect(bounded.http)
    stop = _trickle(trickled, head[:-1])
    try:
        watched()
        got = [_read_until_closed(s) for s in silent + halves + [trickled]]
        waited = time.monotonic() - t0
    finally:
        stop.set()
        for s in silent + halves + [trickled]:
            s.close()
    assert got == [b""] * len(got)  # closed, with nothing to answer: there was no request yet
    assert BODY_TIMEOUT_S * 0.9 <= waited < BODY_TIMEOUT_S + 20, waited
    watched()


def test_a_kept_alive_connection_may_idle_between_requests(bounded, raw_for):
    """The head deadline runs from a request's first byte, not from the last reply."""
    raw = raw_for(bounded.http)
    try:
        assert raw.json("GET", "/healthz")[0] == 200
        time.sleep(BODY_TIMEOUT_S * 2)
        conn_before = raw.conn.sock
        assert raw.json("GET", "/healthz")[0] == 200
        assert raw.conn.sock is conn_before  # the same connection served both
    finally:
        raw.close()


def test_seed_is_an_integer_and_an_integral_float_is_that_integer(bounded, raw_for, code_of):
    raw = raw_for(bounded.http)
    try:
        st, body, _ = raw.json("POST", "/session", {"session_id": "fseed", "seed": -126.0})
        assert st == 201 and body["seed"] == -126 and isinstance(body["seed"], int)
        st, body, _ = raw.json("POST", "/session/fseed/act", {"obs": [0.0] * 5, "seed": -126.0})
        assert st == 200  # the same seed, not a conflict
        for bad in (1.5, 1e300, True, "7"):
            st, body, _ = raw.json("POST", "/session", {"seed": bad})
            assert st == 422 and code_of(body) == "invalid_request" and "'seed'" in body["error"]["message"], (bad, body)
        st, body, _ = raw.json("POST", "/session/fseed/act", {"obs": [1e9] * 4 + [-10**9]})  # at the bound
        assert st == 200 and all(np.isfinite(body["action"])), body
        for big in ([1e30] * 5, [0.0] * 4 + [10**30], [0.0] * 4 + [-1.5e9]):  # beyond: a NaN action otherwise
            st, body, _ = raw.json("POST", "/session/fseed/act", {"obs": big})
            assert st == 422 and code_of(body) == "invalid_obs" and "beyond +-1e+09" in body["error"]["message"], body
        st, body, _ = raw.msg("POST", "/session/fseed/act", {"obs": np.full(5, 2e9, np.float32)})  # the fast path too
        assert st == 422 and code_of(body) == "invalid_obs", body
    finally:
        raw.close()


@pytest.mark.parametrize("method,path,allow", [("TRACE", "/models", "GET"), ("TRACE", "/session/x/act", "POST"),
                                               ("PUT", "/healthz", "GET"), ("PATCH", "/session/x", "GET, DELETE")])
def test_405_names_the_allowed_methods(bounded, raw_for, code_of, method, path, allow):
    raw = raw_for(bounded.http)
    try:
        raw.conn.request(method, path)
        r = raw.conn.getresponse()
        body = json.loads(r.read())
    finally:
        raw.close()
    assert r.status == 405 and code_of(body) == "method_not_allowed"
    assert sorted(m.strip() for m in r.getheader("allow", "").split(",")) == sorted(allow.split(", "))


def test_openapi_admits_what_this_server_accepts(bounded, raw_for):
    raw = raw_for(bounded.http)
    try:
        st, doc, _ = raw.json("GET", "/openapi.json")
    finally:
        raw.close()
    assert st == 200
    comps = doc["components"]["schemas"]
    act = comps["ActRequest"]
    # one model: optional, and null or that model's name
    assert act["required"] == ["obs"]
    assert act["properties"]["model"]["anyOf"] == [{"type": "string", "enum": ["tiny-rnrdp"]}, {"type": "null"}]
    for req in ("ActRequest", "CreateRequest", "ResetRequest"):
        seed = comps[req]["properties"]["seed"]["anyOf"][0]
        assert seed["type"] == "integer" and seed["maximum"] == 2**63 - 1
        arrays = [a for a in comps[req]["properties"]["obs"]["anyOf"] if a.get("type") == "array"]
        assert arrays and all(a["minItems"] == a["maxItems"] == 5 for a in arrays)
        assert all(a["items"] == {"type": "number", "minimum": -1e9, "maximum": 1e9} for a in arrays)
    data = comps["NdArray"]["properties"]["data"]
    assert "prod(shape) * itemsize(dtype)" in data["description"] and data["contentEncoding"] == "base64"
    assert comps["ObsMap"]["additionalProperties"]["anyOf"][0] == {"type": "array"}
    assert "/session" in doc["paths"] and "get" in doc["paths"]["/session"]
    assert "408" in doc["paths"]["/session/{session_id}/act"]["post"]["responses"]
    assert "securitySchemes" not in doc.get("components", {})  # no keys: nothing to send


@pytest.mark.parametrize("sid", [".", "..", "..."])
def test_dot_only_session_keys_are_refused_over_zenoh(bounded, zs, watched, code_of, sid):
    ok, body = zget(zs, key_session("tiny-rnrdp", sid, "act"), wire.encode({"obs": GOOD}))
    assert not ok and body["error"]["status"] == 422 and code_of(body) == "invalid_id", body
    ok, body = zget(zs, key_session("tiny-rnrdp", sid, "get"), None)
    assert not ok and body["error"]["status"] in (404, 422), body  # never a session
    watched()


@pytest.mark.parametrize("checker", ["check_obs", "obs_checker"])
def test_the_obs_bound_is_exact_in_float32_on_the_fast_path(checker):
    """Both fast paths: check_obs's and the per-model checker the engine calls per act."""
    from rnrdp_server.errors import ApiError
    from rnrdp_server import validate
    from rnrdp_server.validate import OBS_ABS_MAX

    check_obs = validate.check_obs if checker == "check_obs" else (lambda obs, dim: validate.obs_checker(dim, {})(obs))

    edge = np.float32(OBS_ABS_MAX)
    above = np.nextafter(edge, np.float32(np.inf))  # the next float32 past the bound: 1e9 + 64
    at = np.zeros(39, np.float32)
    at[3], at[7] = edge, -edge
    out = check_obs(at, 39)
    assert np.array_equal(out, at) and out.flags.writeable
    wide = np.full(39, 9e8, np.float32)  # every value within the bound, the sum of squares far past it
    assert np.array_equal(check_obs(wide, 39), wide)
    for value, words in ((above, "beyond +-1e+09"), (-above, "beyond +-1e+09"), (np.nan, "NaN/Inf"), (np.inf, "NaN/Inf"),
                         (-np.inf, "NaN/Inf")):
        bad = np.zeros(39, np.float32)
        bad[5] = value
        with pytest.raises(ApiError, match=words.replace("+", r"\+")) as e:
            check_obs(bad, 39)
        assert "index [5]" in str(e.value.body()), e.value.body()
