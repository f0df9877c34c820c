"""The ``Transport`` protocol: HTTP and Zenoh behind one interface, the session's
recovery on a reset, and waiting for a server that comes up late."""

from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pytest

from rnrdp_client import PolicyClient, ServerUnavailable, SessionLost, Transport, wire
from rnrdp_client.http_transport import HttpTransport
from rnrdp_client.transport import connect
from rnrdp_client.waiting import until_up
from rnrdp_client.zenoh_transport import ZenohTransport
from rnrdp_server.testing import free_port

TOL = dict(rtol=1e-5, atol=1e-5)


def test_both_transports_are_transports(server):
    for url, cls in ((server.http, HttpTransport), (server.zenoh, ZenohTransport)):
        t = connect(url, timeout_s=5.0)
        try:
            assert isinstance(t, cls) and isinstance(t, Transport)
        finally:
            t.close()
    assert not isinstance(object(), Transport)


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_one_session_through_the_protocol_alone(server, transport, obs_seq, reference):
    """Every Transport method on a real server, through the protocol's names only: the
    same calls give the in-process policy's actions ``(N, C_a)`` over either transport."""
    url = server.http if transport == "http" else server.zenoh
    t: Transport = connect(url, timeout_s=5.0)
    obs = obs_seq(3, seed=21)
    try:
        (m,) = t.models()
        assert m["name"] == "cli-rnrdp" and t.health()
        rid = t.place(m["name"])
        assert (rid is None) if transport == "http" else (rid == t.replica and rid in m["replicas"])
        assert (t.offers(m["name"]) == []) == (transport == "http")
        info = t.create(m["name"], {"model": m["name"], "seed": 13, "obs": obs[0]})
        sid = info["session_id"]
        got = [t.act(m["name"], sid, {"obs": o, "model": m["name"], "create": False})["action"] for o in obs]
        np.testing.assert_allclose(np.stack(got), reference(13, obs), **TOL)
        assert t.get(m["name"], sid)["step"] == 3
        assert t.reset(m["name"], sid, {"seed": 13})["step"] == 0
        t.delete(m["name"], sid)
        with pytest.raises(SessionLost):
            t.get(m["name"], sid)
    finally:
        t.close()
        t.close()  # idempotent


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_reset_of_a_session_lost_behind_the_clients_back(server, transport, obs_seq, reference):
    url = server.http if transport == "http" else server.zenoh
    obs = obs_seq(2, seed=22)
    with PolicyClient(url, seed=14) as pc:
        pc.act(obs[0])
        sid = pc.session_id
        pc.transport.delete(pc.model, sid)  # gone, as after an eviction
        info = pc.reset(first_obs=obs[0])  # a new episode on a lost session: created afresh, laddered
        assert info["step"] == 0 and info["nfe"] == 5 and pc.recoveries == 0
        assert pc.session_id != sid  # the server named the lost one: the new one is named anew
        np.testing.assert_allclose(np.stack([pc.act(o) for o in obs]), reference(14, obs), **TOL)


class _Health(BaseHTTPRequestHandler):
    def log_message(self, *a):  # quiet
        pass

    def do_GET(self):
        body = wire.encode({"status": "ok"})
        self.send_response(200)
        self.send_header("Content-Type", wire.MSGPACK)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.mark.integration  # a real HTTP server thread on loopback, started in the test body
def test_until_up_waits_for_a_server_that_comes_up_late():
    port = free_port()
    t = HttpTransport(f"http://127.0.0.1:{port}", timeout_s=2.0)
    with pytest.raises(ServerUnavailable, match="refused"):  # retry_s 0: one try
        until_up(0, "health", t.health)
    started: list[HTTPServer] = []

    def start_late():
        time.sleep(0.4)
        httpd = HTTPServer(("127.0.0.1", port), _Health)
        started.append(httpd)
        httpd.serve_forever(poll_interval=0.05)

    th = threading.Thread(target=start_late, daemon=True)
    th.start()
    outages: list[dict] = []
    try:
        t0 = time.monotonic()
        assert until_up(10.0, "health", t.health, outages=outages) == {"status": "ok"}
        assert 0.3 < time.monotonic() - t0 < 5
        (o,) = outages
        assert o["op"] == "health" and o["failed_attempts"] >= 2 and "refused" in o["error"] and o["seconds"] >= 0.3
        assert until_up(10.0, "health", t.health, outages=outages) == {"status": "ok"} and len(outages) == 1
    finally:
        t.close()
        while not started and th.is_alive():
            time.sleep(0.05)
        for httpd in started:
            httpd.shutdown()
            httpd.server_close()
