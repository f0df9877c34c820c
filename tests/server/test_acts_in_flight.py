"""``--acts-in-flight N``: an act that comes while its session is busy waits its turn and is
answered in arrival order, exactly as if it had been sent after the reply before it; past
``N`` a 409 that changes nothing; a refused act is never queued; the default is one at a time.
In process (the engine and its worker) and through a real ``rnrdp-serve`` over HTTP, one
connection per act in flight."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rnrdp_client import PolicyClient
from rnrdp_server.config import ServeConfig
from rnrdp_server.engine import ApiError, Engine, ServedModel
from rnrdp_server.testing import ServerProcess, Waiter

TOL = dict(rtol=1e-5, atol=1e-5)
N = 4


@pytest.fixture(scope="module")
def eng(policies):
    e = Engine([ServedModel("r", policies["tiny-rnrdp"]), ServedModel("d", policies["tinydp-dp-ddim8"])],
               ServeConfig(max_wait_ms=0, acts_in_flight=N, forward_delay_ms=20))
    e.start()
    yield e
    e.stop()


def _send(e, sid, msgs):
    """Every message at once (no reply awaited in between): their waiters, in order."""
    out = []
    for m in msgs:
        w = Waiter()
        e.act(sid, m, w)
        out.append(w)
    return out


@pytest.mark.parametrize("model,ref", [("r", "tiny-rnrdp"), ("d", "tinydp-dp-ddim8")])
def test_acts_sent_without_waiting_are_answered_in_order_as_if_one_at_a_time(eng, obs_seq, reference, model, ref):
    obs = obs_seq(9, seed=40)
    bodies = []
    for msgs in ([{"obs": obs[0], "model": model, "seed": 4}], *([{"obs": o} for o in obs[i:i + N]] for i in (1, 5))):
        for w in _send(eng, f"seq-{model}", msgs):  # N at a time: one in flight, N - 1 waiting
            st, body = w.get()
            assert st == 200, body
            bodies.append(body)
    assert [b["step"] for b in bodies] == list(range(9))
    want, _ = reference(ref, 4, obs)
    np.testing.assert_allclose(np.stack([b["action"] for b in bodies]), want, **TOL)
    assert not eng._sessions.get(f"seq-{model}").busy


def test_past_the_limit_a_409_that_changes_nothing_and_a_bad_obs_is_never_queued(eng, obs_seq, reference):
    obs = obs_seq(N + 2, seed=41)
    assert _send(eng, "full", [{"obs": obs[0], "model": "r", "seed": 7}])[0].get()[0] == 200
    ws = _send(eng, "full", [{"obs": o} for o in obs[1:N + 1]])  # one in flight, N - 1 waiting
    with pytest.raises(ApiError) as e:
        eng.act("full", {"obs": obs[N + 1]}, Waiter())
    assert e.value.code == "session_busy" and f"--acts-in-flight {N}" in e.value.message
    with pytest.raises(ApiError) as e:
        eng.act("full", {"obs": np.full(5, np.nan, np.float32)}, Waiter())
    assert e.value.code == "invalid_obs"
    with pytest.raises(ApiError) as e:  # a session with acts waiting is not deleted under them
        eng.delete("full", None)
    assert e.value.code == "session_busy"
    bodies = [w.get()[1] for w in ws]
    want, _ = reference("tiny-rnrdp", 7, obs[:N + 1])  # the refused acts are not in it
    np.testing.assert_allclose(np.stack([b["action"] for b in bodies]), want[1:], **TOL)
    assert [b["step"] for b in bodies] == list(range(1, N + 1))
    assert eng.delete("full", None)["deleted"] is True


def test_one_at_a_time_by_default(policies):
    e = Engine([ServedModel("r", policies["tiny-rnrdp"])], ServeConfig(max_wait_ms=0, forward_delay_ms=50))
    e.start()
    try:
        w = Waiter()
        e.act("one", {"obs": np.zeros(5, np.float32), "model": "r"}, w)  # ladders for 8 x 50 ms
        with pytest.raises(ApiError) as err:
            e.act("one", {"obs": np.zeros(5, np.float32)}, Waiter())
        assert err.value.code == "session_busy" and "--acts-in-flight" not in err.value.message
        assert w.get()[0] == 200
    finally:
        e.stop()
    with pytest.raises(ValueError, match=r"acts_in_flight=0 \(an int in \[1, 64\]\)"):
        ServeConfig(acts_in_flight=0)


def test_over_http_each_act_on_its_own_connection_is_answered_in_order(ckpts, obs_seq, reference):
    """A client that sends every observation one control period after the last, without
    waiting for replies that take longer than the period (the forward is slowed to 3
    periods): every act is answered, in order, with the one-at-a-time actions."""
    srv = ServerProcess(["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--precision", "fp32",
                         "--torch-threads", "1", "--forward-delay-ms", "30", "--acts-in-flight", str(N)]).start()
    try:
        obs = obs_seq(13, seed=42)
        lead = PolicyClient(srv.http, model="tiny-rnrdp", seed=8)
        lead.act(obs[0])  # creates and ladders the session
        clients = [PolicyClient(srv.http, model="tiny-rnrdp", seed=8, session_id=lead.session_id,
                                delete_on_close=False) for _ in range(N)]
        got: dict[int, tuple] = {}

        def act(i):
            c, t0 = clients[i % N], time.monotonic()
            got[i] = (c.act(obs[i]), c.last_timing["step"], t0, time.monotonic())

        threads = []
        for i in range(1, 13):
            if i > N:  # at most N in flight: wait for the oldest
                threads[i - N - 1].join(30)
            threads.append(threading.Thread(target=act, args=(i,)))
            threads[-1].start()
            time.sleep(0.012)  # about a third of each act's forward: a few always wait
        for t in threads:
            t.join(30)
        assert sorted(got) == list(range(1, 13))
        want, _ = reference("tiny-rnrdp", 8, obs)
        np.testing.assert_allclose(np.stack([got[i][0] for i in range(1, 13)]), want[1:], **TOL)
        assert [got[i][1] for i in range(1, 13)] == list(range(1, 13))
        overlapped = sum(got[i][2] < got[i - 1][3] for i in range(2, 13))  # sent before the last reply came
        assert overlapped >= 8, overlapped
        for c in clients:
            c.close()
        lead.close()
    finally:
        assert srv.stop() == 0, srv.log_tail()
