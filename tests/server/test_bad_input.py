"""Bad input gets a 4xx naming the problem, changes no state, and the server keeps serving.

After every refusal an untouched "victim" session acts again and must get exactly the
action it would have got without the bad request in between.
"""

from __future__ import annotations

import json
import socket
from urllib.parse import urlsplit

import msgpack
import numpy as np
import pytest

from rnrdp_client import BadRequest, ModelNotFound, PolicyClient, SessionLost, wire



@pytest.fixture(scope="module")
def victim(server, bystander):
    v = bystander(server.http, 77)
    yield v
    v.pc.close()


@pytest.fixture(scope="module")
def target(server, bystander):
    """A second session that receives the bad requests itself."""
    v = bystander(server.http, 78)
    yield v
    v.pc.close()


def nd(arr: np.ndarray, **over) -> dict:
    m = wire.pack_ndarray(arr)
    m.update(over)
    return m


def raw_msgpack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


GOOD = np.zeros(5, np.float32)

# (name, body bytes, expected status, expected code)
BAD_BODIES = [
    ("wrong obs shape", wire.encode({"obs": np.zeros(4, np.float32)}), 422, "invalid_obs"),
    ("2-d obs", wire.encode({"obs": np.zeros((1, 5), np.float32)}), 422, "invalid_obs"),
    ("obs list too long", wire.encode({"obs": [0.0] * 6}), 422, "invalid_obs"),
    ("obs of strings", wire.encode({"obs": ["a", "b", "c", "d", "e"]}), 422, "invalid_obs"),
    ("obs scalar", wire.encode({"obs": 3.0}), 422, "invalid_obs"),
    ("ragged obs", wire.encode({"obs": [[1.0], [1.0, 2.0]]}), 422, "invalid_obs"),
    ("NaN obs", wire.encode({"obs": np.array([0, np.nan, 0, 0, 0], np.float32)}), 422, "invalid_obs"),
    ("Inf obs", wire.encode({"obs": np.array([0, 0, np.inf, 0, 0], np.float64)}), 422, "invalid_obs"),
    ("+Inf and -Inf float32 obs", wire.encode({"obs": np.array([0, np.inf, -np.inf, 0, 0], np.float32)}), 422, "invalid_obs"),
    ("float64 beyond float32", wire.encode({"obs": np.array([0, 0, 0, 0, 1e300])}), 422, "invalid_obs"),
    # an integer type's minimum, whose absolute value does not fit the type
    ("int64 minimum obs list", wire.encode({"obs": [-(2**63)] * 5}), 422, "invalid_obs"),
    ("int64 minimum obs", wire.encode({"obs": np.full(5, -(2**63), np.int64)}), 422, "invalid_obs"),
    ("int32 minimum obs", wire.encode({"obs": np.array([0, 0, -(2**31), 0, 0], np.int32)}), 422, "invalid_obs"),
    ("uint64 maximum obs", wire.encode({"obs": np.array([0, 0, 0, 0, 2**64 - 1], np.uint64)}), 422, "invalid_obs"),
    ("obs map without state", wire.encode({"obs": {"rgb": np.zeros((2, 2), np.uint8)}}), 422, "invalid_obs"),
    ("object dtype", raw_msgpack({"obs": {"__ndarray__": True, "dtype": "|O", "shape": [5], "data": b"\0" * 40}}), 400, "malformed_body"),
    ("complex dtype", raw_msgpack({"obs": {"__ndarray__": True, "dtype": "<c8", "shape": [5], "data": b"\0" * 40}}), 400, "malformed_body"),
    ("big-endian dtype", raw_msgpack({"obs": {"__ndarray__": True, "dtype": ">f4", "shape": [5], "data": b"\0" * 20}}), 400, "malformed_body"),
    ("size mismatch", raw_msgpack({"obs": nd(GOOD, data=b"\0" * 19)}), 400, "malformed_body"),
    ("negative shape", raw_msgpack({"obs": nd(GOOD, shape=[-5])}), 400, "malformed_body"),
    ("data not bytes", raw_msgpack({"obs": nd(GOOD, data="x" * 20)}), 400, "malformed_body"),
    ("extra ndarray key", raw_msgpack({"obs": nd(GOOD, extra=1)}), 400, "malformed_body"),
    ("msgpack ext type", b"\x81\xa3obs" + msgpack.packb(msgpack.ExtType(5, b"abc")), 400, "malformed_body"),
    ("not msgpack", b"\xc1\xc1\xc1 definitely not msgpack", 400, "malformed_body"),
    ("truncated msgpack", wire.encode({"obs": GOOD})[:-7], 400, "malformed_body"),
    ("two messages", wire.encode({"obs": GOOD}) * 2, 400, "malformed_body"),
    ("empty body", b"", 400, "malformed_body"),
    ("body not a map", wire.encode([1, 2, 3]), 400, "malformed_body"),
    ("missing obs", wire.encode({"model": "tiny-rnrdp"}), 422, "invalid_request"),
    ("unknown field", wire.encode({"obs": GOOD, "sede": 3}), 422, "invalid_request"),
    ("seed not int", wire.encode({"obs": GOOD, "seed": "3"}), 422, "invalid_request"),
    ("seed too big", wire.encode({"obs": GOOD, "seed": 2**64 - 1}), 422, "invalid_request"),
    ("create not bool", wire.encode({"obs": GOOD, "create": 1}), 422, "invalid_request"),
    ("model not str", wire.encode({"obs": GOOD, "model": 3}), 422, "invalid_request"),
]


@pytest.mark.parametrize("name,body,status,code", BAD_BODIES, ids=[b[0] for b in BAD_BODIES])
def test_bad_act_bodies(raw, victim, target, code_of, name, body, status, code):
    # sent to the session that is mid-episode: it must be left exactly as it was
    st, rep, _ = raw.request("POST", f"/session/{target.pc.session_id}/act", body)
    assert (st, code_of(rep)) == (status, code), rep
    assert rep["error"]["status"] == st
    # and to a new id: no session may be created by a refused request
    st2, rep2, _ = raw.request("POST", "/session/never-created/act", body)
    assert 400 <= st2 < 500, rep2
    st3, rep3, _ = raw.request("GET", "/session/never-created")
    assert st3 == 404 and code_of(rep3) == "unknown_session"
    target.check()
    victim.check()


def test_error_messages_name_the_problem(raw, code_of):
    st, rep, _ = raw.msg("POST", "/session/x1/act", {"obs": np.zeros(4, np.float32), "model": "tiny-rnrdp"})
    assert "shape (5,)" in rep["error"]["message"] and "(4,)" in rep["error"]["message"]
    st, rep, _ = raw.msg("POST", "/session/x1/act", {"obs": np.array([0, np.nan, 0, 0, 0], np.float32), "model": "tiny-rnrdp"})
    assert "NaN" in rep["error"]["message"] and "[1]" in rep["error"]["message"]
    st, rep, _ = raw.msg("POST", "/session/x1/act", {"obs": GOOD, "model": "nope"})
    assert st == 404 and code_of(rep) == "unknown_model" and "tiny-rnrdp" in rep["error"]["message"]


def test_json_errors_reply_in_json(raw, code_of):
    st, rep, ctype = raw.json("POST", "/session/j-bad/act", {"obs": [1, 2], "model": "tiny-rnrdp"})
    assert st == 422 and "json" in ctype and code_of(rep) == "invalid_obs"
    st, rep, ctype = raw.request("POST", "/session/j-bad/act", b"{not json", {"Content-Type": "application/json", "Accept": None})
    assert st == 400 and "json" in ctype and code_of(rep) == "malformed_body"
    st, rep, _ = raw.request("POST", "/session/j-bad/act", b'{"obs": [NaN, 0, 0, 0, 0]}', {"Content-Type": "application/json"})
    assert st == 400 and code_of(rep) == "malformed_body"


def test_model_required_and_unknown(raw, victim, code_of):
    st, rep, _ = raw.msg("POST", "/session/nomodel/act", {"obs": GOOD})
    assert st == 400 and code_of(rep) == "model_required"
    st, rep, _ = raw.msg("POST", "/session/nomodel/act", {"obs": GOOD, "model": "no-such-model"})
    assert st == 404 and code_of(rep) == "unknown_model"
    st, rep, _ = raw.msg("POST", "/session", {"model": "no-such-model"})
    assert st == 404 and code_of(rep) == "unknown_model"
    st, rep, _ = raw.request("GET", "/models/no-such-model")
    assert st == 404 and code_of(rep) == "unknown_model"
    victim.check()


def test_session_model_and_seed_conflicts(raw, victim, code_of):
    sid = victim.pc.session_id
    st, rep, _ = raw.msg("POST", f"/session/{sid}/act", {"obs": GOOD, "model": "tinydp-dp-ddim8"})
    assert st == 409 and code_of(rep) == "session_conflict"
    st, rep, _ = raw.msg("POST", f"/session/{sid}/act", {"obs": GOOD, "seed": 1})
    assert st == 409 and code_of(rep) == "session_conflict"
    victim.check()


def test_unsupported_media_type(raw, victim, code_of):
    st, rep, _ = raw.request("POST", "/session/m1/act", b"obs=1", {"Content-Type": "application/x-www-form-urlencoded"})
    assert st == 415 and code_of(rep) == "unsupported_media_type"
    st, rep, _ = raw.request("POST", "/session", b"obs=1", {"Content-Type": "text/plain"})
    assert st == 415 and code_of(rep) == "unsupported_media_type"
    victim.check()


@pytest.mark.parametrize("path", ["/session/curl1/act", "/session", "/session/curl1/reset"])
@pytest.mark.parametrize("ctype", ["application/x-www-form-urlencoded", None], ids=["curl-form", "none"])
def test_a_body_without_a_usable_content_type_gets_a_json_415(raw, victim, code_of, path, ctype):
    """curl -d sends application/x-www-form-urlencoded and Accept */*: the 415 must read in a
    terminal.  A body with no Content-Type at all is refused the same way."""
    body = b'{"obs": [0, 0, 0, 0, 0]}'
    st, rep, rtype = raw.request("POST", path, body, {"Content-Type": ctype, "Accept": "*/*"})
    assert st == 415 and rtype == "application/json", (st, rtype, rep)
    assert code_of(rep) == "unsupported_media_type"
    assert "application/msgpack" in rep["error"]["message"] and "application/json" in rep["error"]["message"]
    st, rep, rtype = raw.request("POST", path, body, {"Content-Type": ctype, "Accept": None})
    assert st == 415 and rtype == "application/json"
    victim.check()


def test_bodiless_posts_need_no_content_type(raw, code_of):
    st, rep, rtype = raw.request("POST", "/session", None, {"Content-Type": None, "Accept": None})
    assert st == 400 and rtype == "application/json" and code_of(rep) == "model_required"  # several served
    st, rep, _ = raw.json("POST", "/session", {"model": "tiny-rnrdp"})
    assert st == 201
    sid = rep["session_id"]
    st, rep, _ = raw.request("POST", f"/session/{sid}/reset", None, {"Content-Type": None, "Accept": None})
    assert st == 200 and rep["session_id"] == sid
    assert raw.request("DELETE", f"/session/{sid}", None, {"Content-Type": None, "Accept": None})[0] == 200


@pytest.mark.parametrize("sid", ["a b", "x" * 129, "semi;colon", "star*", "trailing-newline\n", "caf\u00e9", ".", "..", "..."])
def test_invalid_session_ids(raw, victim, code_of, sid):
    from urllib.parse import quote

    p = quote(sid, safe="")
    for method, path, body in (
        ("POST", f"/session/{p}/act", wire.encode({"obs": GOOD, "model": "tiny-rnrdp"})),
        ("GET", f"/session/{p}", None),
        ("POST", f"/session/{p}/reset", None),
        ("DELETE", f"/session/{p}", None),
    ):
        st, rep, _ = raw.request(method, path, body)
        assert st == 422 and code_of(rep) == "invalid_id", (method, path, rep)
    st, rep, _ = raw.msg("POST", "/session", {"session_id": sid, "model": "tiny-rnrdp"})
    assert st == 422 and code_of(rep) == "invalid_id"
    victim.check()


def test_oversized_body(server, raw, victim, code_of):
    big = wire.encode({"obs": {"state": GOOD, "img": np.zeros(5 * 1024 * 1024, np.uint8)}})
    st, rep, _ = raw.request("POST", f"/session/{victim.pc.session_id}/act", big)
    assert st == 413 and code_of(rep) == "body_too_large"
    st, rep, _ = raw.request("POST", "/session", big)
    assert st == 413 and code_of(rep) == "body_too_large"
    # the client library reports it as a BadRequest
    with PolicyClient(server.http, model="tiny-rnrdp") as pc:
        with pytest.raises(BadRequest, match="limit") as ei:
            pc.act({"state": GOOD, "img": np.zeros(5 * 1024 * 1024, np.uint8)})
        assert ei.value.status == 413
        pc.act(GOOD)
    victim.check()


def test_oversized_content_length_refused_before_the_body(server, victim):
    """Content-Length over the limit: 413 at once, without waiting for the body."""
    u = urlsplit(server.http)
    with socket.create_connection((u.hostname, u.port), timeout=10) as s:
        s.sendall(
            b"POST /session/huge/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
            b"Content-Length: 1000000000\r\n\r\n" + b"\x81"
        )
        data = b""
        while True:  # the server answers at once and closes the connection
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    assert data.startswith(b"HTTP/1.1 413"), data[:200]
    assert b"connection: close" in data.lower()
    assert b"body_too_large" in data
    victim.check()


def test_unknown_session_for_reset_delete_get_and_act(raw, victim, code_of):
    for method, path in (("POST", "/session/ghost/reset"), ("DELETE", "/session/ghost"), ("GET", "/session/ghost")):
        st, rep, _ = raw.request(method, path)
        assert st == 404 and code_of(rep) == "unknown_session"
    st, rep, _ = raw.msg("POST", "/session/ghost/act", {"obs": GOOD, "model": "tiny-rnrdp", "create": False})
    assert st == 404 and code_of(rep) == "unknown_session"
    victim.check()


def test_bad_reset_and_create_bodies_change_nothing(raw, target, code_of):
    sid = target.pc.session_id
    st, rep, _ = raw.msg("POST", f"/session/{sid}/reset", {"obs": np.zeros(2, np.float32)})
    assert st == 422 and code_of(rep) == "invalid_obs"
    st, rep, _ = raw.msg("POST", f"/session/{sid}/reset", {"seed": "x"})
    assert st == 422 and code_of(rep) == "invalid_request"
    st, rep, _ = raw.msg("POST", "/session", {"model": "tiny-rnrdp", "obs": [np.nan] * 5})
    assert st == 422 and code_of(rep) == "invalid_obs"
    st, rep, _ = raw.msg("POST", "/session", {"model": "tiny-rnrdp", "bogus": 1})
    assert st == 422 and code_of(rep) == "invalid_request"
    target.check()


def test_unknown_route_and_method(raw, code_of):
    st, rep, _ = raw.request("GET", "/nope")
    assert st == 404 and code_of(rep) == "not_found"
    st, rep, _ = raw.request("PUT", "/models")
    assert st == 405 and code_of(rep) == "method_not_allowed"


def test_client_exceptions(server, victim):
    with pytest.raises(ModelNotFound):
        PolicyClient(server.http, model="no-such-model")
    with pytest.raises(ModelNotFound, match="several models"):
        PolicyClient(server.http)
    with PolicyClient(server.http, model="tiny-rnrdp") as pc:
        with pytest.raises(BadRequest, match="shape") as ei:
            pc.act(np.zeros(7, np.float32))
        assert ei.value.status == 422 and ei.value.code == "invalid_obs"
        with pytest.raises(BadRequest, match="NaN"):
            pc.act(np.full(5, np.nan, np.float32))
        pc.act(GOOD)
        raw_delete = PolicyClient(server.http, model="tiny-rnrdp", session_id=pc.session_id)
        raw_delete._live = True
        raw_delete.close()  # the session is gone behind pc's back
        with pytest.raises(SessionLost) as el:
            pc.act(GOOD)
        assert el.value.reason == "unknown_session"
    victim.check()


@pytest.mark.parametrize(
    "obs,index",
    [
        ([-(2**63)] * 5, "[0, 1, 2, 3, 4]"),
        (np.array([0, -(2**63), 0, 0, 0], "<i8"), "[1]"),
        (np.array([0, 0, -(2**31), 0, 0], "<i4"), "[2]"),
        (np.array([0, 0, 0, 0, 2**64 - 1], "<u8"), "[4]"),
    ],
    ids=["json list int64 min", "<i8 min", "<i4 min", "<u8 max"],
)
def test_integer_extremes_are_beyond_the_bound(raw, victim, code_of, obs, index):
    """np.abs leaves an integer type's minimum negative: the bound must hold on both sides."""
    if isinstance(obs, list):
        st, rep, _ = raw.json("POST", "/session/int-extreme/act", {"obs": obs, "model": "tiny-rnrdp"})
    else:
        st, rep, _ = raw.msg("POST", "/session/int-extreme/act", {"obs": obs, "model": "tiny-rnrdp"})
    assert st == 422 and code_of(rep) == "invalid_obs", rep
    assert "beyond +-1e+09" in rep["error"]["message"] and f"at index {index}" in rep["error"]["message"], rep
    assert raw.request("GET", "/session/int-extreme")[0] == 404
    victim.check()


DOTS = (".", "..", "...")


@pytest.mark.parametrize("raw_sid", ["%2e%2e", "%2E%2E", ".%2e", "%2e", "%2e%2e%2e"])
def test_dot_only_ids_never_become_sessions(raw, victim, code_of, raw_sid):
    """Percent-encoded dots are decoded by the HTTP stack: whatever route that lands on, no
    session of a dot-only id may come of it."""
    body = wire.encode({"obs": GOOD, "model": "tiny-rnrdp"})
    for method, path, b in (("POST", f"/session/{raw_sid}/act", body), ("POST", f"/session/{raw_sid}/reset", None),
                            ("GET", f"/session/{raw_sid}", None), ("DELETE", f"/session/{raw_sid}", None)):
        st, rep, ctype = raw.request(method, path, b, {"Accept": "application/json"})
        assert 400 <= st < 500 and "json" in ctype, (method, path, st, rep)
        code_of(rep)  # the documented error body
    st, listed, _ = raw.request("GET", "/session")
    assert st == 200
    assert not [s for s in listed["sessions"] if not s["session_id"].strip(".")], listed
    victim.check()


def test_dot_only_act_is_refused_saying_why(raw, code_of):
    for sid in DOTS:
        st, rep, _ = raw.msg("POST", f"/session/{sid}/act", {"obs": GOOD, "model": "tiny-rnrdp"})
        assert st == 422 and code_of(rep) == "invalid_id", rep
        assert "only dots" in rep["error"]["message"] and "proxy" in rep["error"]["message"], rep
    st, rep, _ = raw.msg("POST", "/session/.x./act", {"obs": GOOD, "model": "tiny-rnrdp"})  # dots among others: fine
    assert st == 200, rep
    assert raw.request("DELETE", "/session/.x.")[0] == 200


MALFORMED_HEADS = (
    b"GARBAGE\r\n\r\n",
    b"GET /healthz HTTP/1.1\r\nHost: x\r\nno colon in this header line\r\n\r\n",
    b"GET /a\x00b HTTP/1.1\r\nHost: x\r\n\r\n",
)


def _reply_then_close(base: str, data: bytes) -> bytes:
    u = urlsplit(base)
    with socket.create_connection((u.hostname, u.port), timeout=10) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


def test_malformed_heads_get_the_json_400_and_few_log_lines(server, victim):
    from pathlib import Path

    def warnings() -> int:
        return Path(server.log_path).read_text(errors="replace").count("Invalid HTTP request received")

    before = warnings()
    for i in range(300):
        data = _reply_then_close(server.http, MALFORMED_HEADS[i % len(MALFORMED_HEADS)])
        head, _, body = data.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 400 "), data[:200]
        lower = head.lower()
        assert b"content-type: application/json" in lower and b"connection: close" in lower, head
        err = json.loads(body)["error"]
        assert (err["status"], err["code"]) == (400, "malformed_request") and err["message"], err
        if i % 100 == 0:
            victim.check()
    # at most one line per 10 s; the run above takes seconds
    assert warnings() - before <= 2, server.log_tail()
    victim.check()
