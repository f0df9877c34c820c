"""Faults a control loop rides out: a server killed with SIGKILL mid-episode and started
again (HTTP and Zenoh), and retries that give up with a clear error after ``retry_s``."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rnrdp_client import PolicyClient, ServerUnavailable
from rnrdp_server.testing import ServerProcess, free_port

TOL = dict(rtol=1e-5, atol=1e-5)
STEPS, KILL_AT = 30, 12


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_kill_9_and_restart_mid_episode_the_client_finishes_it(ckpt, server_args, transport, obs_seq, reference):
    hport, zport = free_port(), free_port()
    # a slow forward, so that the kill lands while acts are in flight
    args = server_args(ckpt, hport, zport, extra=["--debug-forward-delay-ms", "20"])
    url = f"http://127.0.0.1:{hport}" if transport == "http" else f"zenoh:tcp/127.0.0.1:{zport}"
    obs = obs_seq(STEPS, seed=31)
    srv = ServerProcess(args).start()
    restarted: list[ServerProcess] = []
    pc = PolicyClient(url, seed=32, retry_s=60)
    reached = threading.Event()

    def chaos():
        reached.wait(60)
        srv.kill()  # SIGKILL: no goodbye, sessions gone
        time.sleep(1.0)
        restarted.append(ServerProcess(args).start())

    th = threading.Thread(target=chaos)
    th.start()
    try:
        pc.create(first_obs=obs[0])
        first_id = pc.session_id
        actions, recovered = [], []
        for t in range(STEPS):
            if t == KILL_AT:
                reached.set()
                time.sleep(0.05)
            actions.append(pc.act(obs[t]))
            recovered.append(pc.last_timing["recovered"])
        th.join(60)
        assert restarted and restarted[0].alive()
        # the episode finished; one outage, ridden out by re-creating and re-laddering the session
        assert len(actions) == STEPS and pc.recoveries == 1 and recovered.count(True) == 1
        (o,) = pc.outages
        assert o["op"] == "act" and o["session_recreated"] and o["failed_attempts"] >= 1
        assert o["seconds"] >= 1.0  # at least the second the server was down
        k = recovered.index(True)
        assert KILL_AT <= k <= KILL_AT + 3  # the act the kill lands in (a loaded machine may be a step late)
        np.testing.assert_allclose(np.stack(actions[:k]), reference(32, obs[:k]), **TOL)
        np.testing.assert_allclose(np.stack(actions[k:]), reference(32, obs[k:]), **TOL)  # a fresh session on obs[k]
        assert pc.session_id != first_id and pc.info()["step"] == STEPS - k
        if transport == "zenoh":  # a restarted process is a new replica: the session moved to it
            assert pc.replica_id == restarted[0].replica
    finally:
        reached.set()
        th.join(60)
        pc.close()
        srv.kill()
        for s in restarted:
            assert s.stop() == 0, s.log_tail()


def test_retries_give_up_after_retry_s_with_a_clear_error():
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens
    t0 = time.monotonic()
    with pytest.raises(ServerUnavailable) as ei:
        PolicyClient(url, retry_s=1.5)
    spent = time.monotonic() - t0
    msg = str(ei.value)
    assert 1.0 <= spent < 5.0, spent
    assert url in msg and "gave up after 1." in msg and "failed attempts (retry_s=1.5)" in msg and "connection refused" in msg
    # without retry_s (and without auto_recover) it fails at once, as before
    t0 = time.monotonic()
    with pytest.raises(ServerUnavailable, match="connection refused") as ei:
        PolicyClient(url)
    assert time.monotonic() - t0 < 1.0 and "gave up" not in str(ei.value)
    with pytest.raises(ValueError, match="retry_s must be >= 0"):
        PolicyClient(url, retry_s=-1)


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_a_server_that_stays_down_ends_the_episode_after_retry_s(ckpt, server_args, transport, obs_seq):
    hport, zport = free_port(), free_port()
    url = f"http://127.0.0.1:{hport}" if transport == "http" else f"zenoh:tcp/127.0.0.1:{zport}"
    srv = ServerProcess(server_args(ckpt, hport, zport)).start()
    obs = obs_seq(2, seed=33)
    with PolicyClient(url, seed=1, retry_s=1.0, timeout_s=2.0) as pc:
        pc.act(obs[0])
        srv.kill()
        t0 = time.monotonic()
        with pytest.raises(ServerUnavailable) as ei:
            pc.act(obs[1])
        spent = time.monotonic() - t0
        assert 0.7 <= spent < 6.0, spent
        msg = str(ei.value)
        assert "gave up after" in msg and "(retry_s=1)" in msg
        if transport == "zenoh":  # the query ended at once: the message says so, not "within 2 s"
            assert "the query ended after" in msg and "within" not in msg
    # no retries: the same outage is reported at once, saying what happened
    srv = ServerProcess(server_args(ckpt, hport, zport)).start()
    try:
        pc = PolicyClient(url, seed=1, timeout_s=2.0)
        pc.act(obs[0])
    finally:
        srv.kill()
    t0 = time.monotonic()
    with pytest.raises(ServerUnavailable) as ei:
        pc.act(obs[1])
    assert time.monotonic() - t0 < 1.5
    if transport == "zenoh":
        assert "the query ended after" in str(ei.value) and "within" not in str(ei.value)
    else:
        assert "refused" in str(ei.value) or "connection lost" in str(ei.value)
    pc.close()


def test_a_timed_out_act_is_retried_once_the_server_is_done_with_it(ckpt, server_args, obs_seq):
    """A reply later than ``timeout_s`` is an outage too: the retry meets 409 session_busy
    while the first act still runs, waits it out, and then gets the next action (the
    timed-out one's action is lost with its reply: the step counter says so)."""
    # laddering is 6 forwards of 100 ms more each (0.6 s), a relaying act one (0.1 s)
    srv = ServerProcess(server_args(ckpt, 0, None, extra=["--debug-forward-delay-ms", "100"])).start()
    try:
        obs = obs_seq(2, seed=34)
        with PolicyClient(srv.http, seed=2, timeout_s=0.35, retry_s=20) as pc:
            pc.act(obs[0])  # times out while laddering, then is retried until the session is free
            (o,) = pc.outages
            assert "no reply within 0.35 s" in o["error"] and o["failed_attempts"] >= 2 and not o["session_recreated"]
            assert pc.last_timing["step"] == 1 and pc.recoveries == 0
            pc.act(obs[1])
            assert pc.last_timing["step"] == 2 and len(pc.outages) == 1
    finally:
        assert srv.stop() == 0, srv.log_tail()
