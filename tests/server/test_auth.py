"""API keys against a real ``rnrdp-serve`` (HTTP and Zenoh): 401 without a known key,
sessions owned by their key (any other key sees 404 exactly as for an id never made), the
per-key quota, SIGHUP re-reading the keys file, and keys kept out of the logs."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from rnrdp_client import PolicyClient, SessionLost, Unauthorized, list_models, wire
from rnrdp_client.protocol import ATTACHMENT_KEY, key_create, key_healthz, key_models, key_session
from rnrdp_server.auth import KeyRing, KeysFileError, attachment_key, bearer_token, parse_keys
from rnrdp_server.cli import build_parser
from rnrdp_server.cli import main as serve_main
from rnrdp_server.errors import ApiError
from rnrdp_server.testing import ServerProcess, free_port

KEYS = {"alice": "alice-3f9c2b7e1d", "bob": "bob-8a1e4c0f55", "carol": "carol-77d2e9b013"}
QUOTA = 3
OBS = np.linspace(-1, 1, 5).astype(np.float32)


def keys_file(path, keys: dict[str, str]) -> str:
    path.write_text("# rnrdp API keys\n\n" + "".join(f"{n}:{k}\n" for n, k in keys.items()))
    path.chmod(0o600)
    return str(path)


def bearer(name: str | None) -> dict:
    return {"Authorization": f"Bearer {KEYS[name]}"} if name else {}


@pytest.fixture(scope="module")
def keyed(ckpts, tmp_path_factory):
    """One model served with API keys over HTTP and Zenoh; access log on, debug logging."""
    d = tmp_path_factory.mktemp("keys")
    zport = free_port()
    srv = ServerProcess(
        [
            "--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0",
            "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
            "--api-keys", keys_file(d / "keys", KEYS), "--max-sessions-per-key", str(QUOTA),
            "--access-log", "--log-level", "debug", "--torch-threads", "1",
        ]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    list_models(srv.zenoh, api_key=KEYS["alice"])  # the Zenoh routes are up
    yield srv
    assert srv.stop() == 0, srv.log_tail()


@pytest.fixture(scope="module")
def zs(keyed):
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    s = zenoh.open(make_config(connect=[keyed.zenoh[len("zenoh:"):]], multicast_scouting=False))
    yield s
    s.close()


def zget(zs, key: str, msg=None, who: str | None = None, attachment: bytes | None = None):
    """(ok, decoded body) of the first reply to a raw query made as ``who``."""
    att = attachment if attachment is not None else (wire.encode({ATTACHMENT_KEY: KEYS[who]}) if who else None)
    payload = wire.encode(msg) if msg is not None else None
    for r in zs.get(key, payload=payload, attachment=att, timeout=10):
        if r.ok is not None:
            return True, wire.decode(r.ok.payload.to_bytes())
        return False, wire.decode(r.err.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


# -- the keys file -------------------------------------------------------------------------
def test_keys_file_lines_comments_and_errors():
    ring = parse_keys("# comment\n\n  alice:k1:with:colons  \nbob:k2\n", "f")
    assert [n for _, n in ring] == ["alice", "bob"]
    bad = {
        "alice k1\n": "line 1: expected NAME:KEY",
        "ok:k0\nbad name:k1\n": "line 2: key name 'bad name'",
        "alice:\n": "line 1: key 'alice' is empty",
        "alice:k 1\n": "line 1: key 'alice' has whitespace",
        "alice:k\u00e91\n": "line 1: key 'alice' has characters outside printable ASCII",
        "alice:k1\nalice:k2\n": "line 2: key name 'alice' appears twice",
        "alice:samekey\nbob:samekey\n": "line 2: key 'bob' is the same key",
        "# only comments\n\n": "holds no NAME:KEY line",
    }
    for text, want in bad.items():
        with pytest.raises(KeysFileError) as ei:
            parse_keys(text, "--api-keys K")
        msg = str(ei.value)
        assert want in msg and msg.startswith("--api-keys K") and "\n" not in msg, msg
        for secret in ("k1", "k2", "samekey", "k 1"):
            assert f":{secret}" not in msg and f"'{secret}'" not in msg, msg  # a key is never echoed


def test_key_ring_identifies_in_constant_time_and_refuses_clearly(tmp_path):
    ring = KeyRing(keys_file(tmp_path / "k", KEYS))
    assert ring.enabled and ring.names() == list(KEYS)
    assert ring.owner(KEYS["bob"]) == "bob" and ring.identify(KEYS["bob"] + "x") is None
    for key, why in ((None, "needs an API key"), ("", "needs an API key"), ("nope", "not one this server knows")):
        with pytest.raises(ApiError) as ei:
            ring.owner(key)
        assert ei.value.status == 401 and ei.value.code == "unauthorized" and why in ei.value.message
    assert KeyRing().owner(None) is None and not KeyRing().enabled  # no file: open
    assert bearer_token("Bearer abc") == bearer_token("bearer  abc ") == "abc"
    assert bearer_token("Basic abc") is None and bearer_token(None) is None and bearer_token("Bearer") is None
    assert attachment_key(wire.encode({ATTACHMENT_KEY: "abc"})) == "abc" and attachment_key(None) is None
    for att in (b"\xc1garbage", wire.encode({"key": "abc"}), wire.encode({ATTACHMENT_KEY: 5}), b"\x00" * 5000):
        with pytest.raises(ApiError) as ei:
            attachment_key(att)
        assert ei.value.status == 401


def test_malformed_or_missing_keys_file_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.write_text("alice:secret-one\nthis line has no colon\n")
    for path, want in ((bad, f"--api-keys {bad}, line 2: expected NAME:KEY"), (tmp_path / "none", "no such file")):
        rc = serve_main(["--ckpt", str(tmp_path / "never-loaded.pt"), "--http", "127.0.0.1:0", "--api-keys", str(path)])
        err = capsys.readouterr().err
        assert rc == 2 and want in err, err
        assert err.count("\n") == 1 and "Traceback" not in err and "secret-one" not in err


def test_keys_file_from_the_environment(monkeypatch):
    monkeypatch.setenv("RNRDP_API_KEYS_FILE", "/etc/rnrdp/api-keys")
    assert build_parser().parse_args(["--ckpt", "x.pt"]).api_keys == "/etc/rnrdp/api-keys"
    monkeypatch.setenv("RNRDP_API_KEYS_FILE", "")  # set but empty: an open server
    assert build_parser().parse_args(["--ckpt", "x.pt"]).api_keys is None


# -- HTTP ----------------------------------------------------------------------------------
ROUTES = [
    ("GET", "/models", None), ("GET", "/models/tiny-rnrdp", None), ("GET", "/metrics", None),
    ("GET", "/openapi.json", None), ("GET", "/session", None), ("GET", "/session/s1", None),
    ("DELETE", "/session/s1", None), ("POST", "/session", {"session_id": "s1"}),
    ("POST", "/session/s1/act", {"obs": OBS}), ("POST", "/session/s1/reset", {}), ("GET", "/no-such-route", None),
    ("TRACE", "/models", None),
]


@pytest.mark.parametrize("who", [None, "wrong", "other-scheme"])
def test_http_refuses_every_route_but_healthz_without_a_known_key(keyed, raw_for, code_of, who):
    headers = {None: {}, "wrong": {"Authorization": "Bearer " + KEYS["alice"][:-1]},
               "other-scheme": {"Authorization": "Basic " + KEYS["alice"]}}[who]
    raw = raw_for(keyed.http)
    try:
        for method, path, msg in ROUTES:
            st, body, _ = raw.msg(method, path, msg, headers=headers)
            assert st == 401 and code_of(body) == "unauthorized", (method, path, st, body)
            assert KEYS["alice"][:-1] not in body["error"]["message"]
        st, body, _ = raw.msg("GET", "/healthz", headers=headers)
        assert st == 200 and body["status"] == "ok"
        r = raw.conn
        r.request("GET", "/models")
        resp = r.getresponse()
        resp.read()
        assert resp.status == 401 and resp.getheader("www-authenticate", "").startswith("Bearer")
        r.close()
    finally:
        raw.close()
    # none of those refusals made a session
    st, body, _ = raw_for(keyed.http).msg("GET", "/session/s1", headers=bearer("alice"))
    assert st == 404


def test_http_foreign_key_sees_404_exactly_as_for_a_missing_id(keyed, raw_for, code_of):
    a, b = raw_for(keyed.http), raw_for(keyed.http)
    ha, hb = bearer("alice"), bearer("bob")
    try:
        st, body, _ = a.msg("POST", "/session", {"session_id": "owned", "seed": 11, "obs": OBS}, headers=ha)
        assert st == 201, body
        st, body, _ = a.msg("POST", "/session/owned/act", {"obs": OBS}, headers=ha)
        assert st == 200 and body["step"] == 0
        before = a.msg("GET", "/session/owned", headers=ha)[1]

        def refusals(sid):
            out = []
            for method, path, msg in (("POST", f"/session/{sid}/act", {"obs": OBS, "create": False}),
                                      ("POST", f"/session/{sid}/reset", {"seed": 666}),
                                      ("GET", f"/session/{sid}", None), ("DELETE", f"/session/{sid}", None)):
                st, body, _ = b.msg(method, path, msg, headers=hb)
                out.append((st, code_of(body), body["error"]["message"].replace(sid, "ID")))
            return out

        foreign, missing = refusals("owned"), refusals("never-made")
        assert foreign == missing and {x[:2] for x in foreign} == {(404, "unknown_session")}
        st, listed, _ = b.msg("GET", "/session", headers=hb)
        assert st == 200 and "owned" not in [s["session_id"] for s in listed["sessions"]]
        # alice's session is untouched: same seed and step, still hers
        after = a.msg("GET", "/session/owned", headers=ha)[1]
        assert (after["seed"], after["step"], after["nfe_total"]) == (before["seed"], before["step"], before["nfe_total"]) == (11, 1, 8)
        assert [s["session_id"] for s in a.msg("GET", "/session", headers=ha)[1]["sessions"]] == ["owned"]
        # bob may use the same id: that is his own session, alice's goes on as before
        st, body, _ = b.msg("POST", "/session", {"session_id": "owned", "seed": 5}, headers=hb)
        assert st == 201 and body["seed"] == 5
        st, body, _ = a.msg("POST", "/session/owned/act", {"obs": OBS}, headers=ha)
        assert st == 200 and body["step"] == 1
        assert b.msg("GET", "/session/owned", headers=hb)[1]["step"] == 0
        for r, h in ((a, ha), (b, hb)):
            assert r.msg("DELETE", "/session/owned", headers=h)[0] == 200
    finally:
        a.close()
        b.close()


def test_per_key_quota_is_429_and_leaves_other_keys_alone(keyed, raw_for, code_of):
    c, b = raw_for(keyed.http), raw_for(keyed.http)
    try:
        for i in range(QUOTA):
            assert c.msg("POST", "/session", {"session_id": f"q{i}"}, headers=bearer("carol"))[0] == 201
        st, body, _ = c.msg("POST", "/session", {"session_id": "one-too-many"}, headers=bearer("carol"))
        assert st == 429 and code_of(body) == "too_many_sessions" and "--max-sessions-per-key 3" in body["error"]["message"]
        st, body, _ = c.msg("POST", "/session/one-too-many/act", {"obs": OBS}, headers=bearer("carol"))
        assert st == 429  # an act that would create one too
        assert b.msg("POST", "/session", {"session_id": "q0"}, headers=bearer("bob"))[0] == 201
        assert c.msg("DELETE", "/session/q0", headers=bearer("carol"))[0] == 200
        assert c.msg("POST", "/session", {"session_id": "q3"}, headers=bearer("carol"))[0] == 201
        listed = c.msg("GET", "/session", headers=bearer("carol"))[1]["sessions"]
        assert sorted(s["session_id"] for s in listed) == ["q1", "q2", "q3"]
        for sid in ("q1", "q2", "q3"):
            c.msg("DELETE", f"/session/{sid}", headers=bearer("carol"))
        b.msg("DELETE", "/session/q0", headers=bearer("bob"))
    finally:
        c.close()
        b.close()


def test_policy_client_sends_its_key_and_reads_the_environment(keyed, monkeypatch):
    with pytest.raises(Unauthorized) as ei:
        PolicyClient(keyed.http)
    assert ei.value.status == 401
    with PolicyClient(keyed.http, api_key=KEYS["alice"], session_id="pc1") as pc:
        pc.act(OBS)
        assert pc.info()["step"] == 1
        monkeypatch.setenv("RNRDP_API_KEY", KEYS["bob"])
        with PolicyClient(keyed.http, session_id="pc1") as other:  # bob's, from the environment
            with pytest.raises(SessionLost):
                other.info()
            other.act(OBS)
            assert other.info()["step"] == 1
        assert pc.info()["step"] == 1
    with pytest.raises(ValueError, match="whitespace"):
        PolicyClient(keyed.http, api_key="has space")
    monkeypatch.setenv("RNRDP_API_KEY", "")  # set but empty: no key, so refused by the server
    with pytest.raises(Unauthorized):
        PolicyClient(keyed.http)


def test_rnrdp_client_api_key_flag(keyed, capsys):
    from rnrdp_sim.cli import main as client_main

    rc = client_main(["--list-models", "--server", keyed.http, "--json", "--api-key", KEYS["carol"]])
    out = capsys.readouterr().out
    assert rc == 0 and '"tiny-rnrdp"' in out
    rc = client_main(["--list-models", "--server", keyed.http, "--api-key", "not-a-key"])
    err = capsys.readouterr().err
    assert rc != 0 and "refused this client's API key" in err and "--api-key" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    rc = client_main(["--list-models", "--server", keyed.http, "--api-key", "two words"])
    err = capsys.readouterr().err
    assert rc == 2 and "whitespace" in err and err.count("\n") == 1 and "two words" not in err


def test_a_websocket_upgrade_gets_nowhere(keyed):
    import socket
    from urllib.parse import urlsplit

    u = urlsplit(keyed.http)
    with socket.create_connection((u.hostname, u.port), timeout=30) as s:
        s.sendall(b"GET /session HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
        head = s.recv(4096)
    assert head.split(b"\r\n", 1)[0] in (b"HTTP/1.1 403 Forbidden", b"HTTP/1.1 401 Unauthorized"), head[:200]


def test_openapi_declares_the_bearer_scheme(keyed, raw_for):
    raw = raw_for(keyed.http)
    try:
        st, doc, _ = raw.msg("GET", "/openapi.json", headers=bearer("alice"))
    finally:
        raw.close()
    assert st == 200 and doc["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert doc["paths"]["/healthz"]["get"]["security"] == [] and "401" not in doc["paths"]["/healthz"]["get"]["responses"]
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            if path != "/healthz":
                assert op["security"] == [{"bearer": []}] and "401" in op["responses"], (method, path)


# -- Zenoh ---------------------------------------------------------------------------------
def test_zenoh_refuses_without_a_known_key(keyed, zs, code_of):
    keys = [key_models(), "rnrdp/tiny-rnrdp/metadata", key_create("tiny-rnrdp"),
            key_session("tiny-rnrdp", "z1", "act"), key_session("tiny-rnrdp", "z1", "get")]
    for att in (None, wire.encode({ATTACHMENT_KEY: "wrong"}), b"not msgpack"):
        for k in keys:
            msg = {"obs": OBS} if k.endswith("act") else None
            ok, body = zget(zs, k, msg, attachment=att)
            assert not ok and code_of(body) == "unauthorized", (k, body)
    ok, body = zget(zs, key_healthz())
    assert ok and body["status"] == "ok"
    with pytest.raises(Unauthorized):
        list_models(keyed.zenoh, timeout_s=5)
    ok, body = zget(zs, key_session("tiny-rnrdp", "z1", "get"), who="alice")
    assert not ok and code_of(body) == "unknown_session"  # the refused create made nothing


def test_zenoh_foreign_key_sees_404_exactly_as_for_a_missing_id(keyed, zs, code_of, raw_for):
    with PolicyClient(keyed.zenoh, api_key=KEYS["alice"], session_id="zown", seed=3) as pc:
        pc.create(first_obs=OBS)
        pc.act(OBS)

        def refusals(sid):
            out = []
            for op, msg in (("act", {"obs": OBS, "create": False}), ("reset", {"seed": 666}), ("get", None), ("delete", None)):
                ok, body = zget(zs, key_session("tiny-rnrdp", sid, op), msg, who="bob")
                assert not ok
                out.append((body["error"]["status"], code_of(body), body["error"]["message"].replace(sid, "ID")))
            return out

        assert refusals("zown") == refusals("zmissing")
        assert {x[:2] for x in refusals("zown")} == {(404, "unknown_session")}
        info = pc.info()
        assert (info["seed"], info["step"]) == (3, 1)
        # over HTTP too, the session is alice's and nobody else's: one owner, both transports
        r = raw_for(keyed.http)
        try:
            st, body, _ = r.msg("GET", "/session/zown", headers=bearer("alice"))
            assert st == 200 and body["step"] == 1
            assert r.msg("GET", "/session/zown", headers=bearer("bob"))[0] == 404
        finally:
            r.close()


def test_no_key_appears_in_the_server_logs(keyed):
    text = keyed.log_tail(10_000_000) + "".join(keyed.stdout_tail)
    assert "POST /session" in text or "GET /models" in text, "the access log was not captured"
    for key in KEYS.values():
        assert key not in text
        assert key[:-1] not in text  # nor the near-miss keys the tests sent


# -- SIGHUP and the open server ------------------------------------------------------------
def test_sighup_rereads_the_keys_file(ckpts, tmp_path, raw_for):
    path = tmp_path / "keys"
    keys_file(path, {"alice": KEYS["alice"]})
    srv = ServerProcess(["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--api-keys", str(path), "--torch-threads", "1"]).start()
    raw = raw_for(srv.http)

    def status(who):
        return raw.msg("GET", "/models", headers=bearer(who))[0]

    def until(cond, what):
        deadline = time.monotonic() + 20
        while not cond():
            assert time.monotonic() < deadline, f"{what}:\n{srv.log_tail()}"
            time.sleep(0.05)

    try:
        assert (status("alice"), status("bob")) == (200, 401)
        keys_file(path, {"bob": KEYS["bob"]})
        os.kill(srv.proc.pid, signal.SIGHUP)
        until(lambda: status("bob") == 200, "bob's key never took effect")
        assert status("alice") == 401
        path.write_text("bob " + KEYS["bob"] + "\n")  # broken: the keys in use stay
        os.kill(srv.proc.pid, signal.SIGHUP)
        until(lambda: "keeping the 1 key(s) in use" in srv.log_tail(), "the bad file was not reported")
        assert status("bob") == 200 and srv.alive()
        assert KEYS["bob"] not in srv.log_tail(100_000)
    finally:
        raw.close()
        assert srv.stop() == 0, srv.log_tail()


def test_sighup_rereads_the_keys_file_of_a_zenoh_only_server(ckpts, tmp_path):
    """Without HTTP the main thread waits on an event instead of running uvicorn's loop:
    the signal must get through there too."""
    path = tmp_path / "keys"
    keys_file(path, {"alice": KEYS["alice"]})
    zep = f"tcp/127.0.0.1:{free_port()}"
    srv = ServerProcess(["--ckpt", ckpts["rnrdp"], "--no-http", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", zep,
                         "--api-keys", str(path), "--torch-threads", "1"]).start()
    url = f"zenoh:{zep}"
    try:
        assert list_models(url, api_key=KEYS["alice"])
        keys_file(path, {"bob": KEYS["bob"]})
        os.kill(srv.proc.pid, signal.SIGHUP)
        deadline = time.monotonic() + 20
        while "SIGHUP: re-read" not in srv.log_tail():
            assert time.monotonic() < deadline, srv.log_tail()
            time.sleep(0.05)
        assert list_models(url, api_key=KEYS["bob"])
        with pytest.raises(Unauthorized):
            list_models(url, api_key=KEYS["alice"])
    finally:
        assert srv.stop() == 0, srv.log_tail()


def test_an_open_server_warns_once_at_start(server):
    text = server.log_tail(10_000_000)
    assert text.count("no --api-keys: the server is open") == 1, text[-2000:]
