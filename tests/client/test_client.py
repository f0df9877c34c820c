"""The client library against a real ``rnrdp-serve``: contract, errors, recovery."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

import rnrdp_client
from rnrdp_client import (
    BadRequest,
    ModelNotFound,
    PolicyClient,
    RnrdpError,
    ServerUnavailable,
    SessionLost,
    list_models,
)
from rnrdp_server.testing import free_port

TOL = dict(rtol=1e-5, atol=1e-5)
CONTRACT_META = {
    "name", "kind", "env_id", "control_mode", "obs_dim", "action_dim", "obs_horizon", "buffer_size",
    "action_horizon", "nfe_per_action", "sampler", "max_episode_steps", "control_hz",
}


def test_client_imports_without_torch():
    code = (
        "import sys\n"
        "import rnrdp_client\n"
        "from rnrdp_client import PolicyClient, list_models, wire, protocol, errors\n"
        "import rnrdp_client.client\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert not [m for m in sys.modules if m.startswith('rnrdp_server') or m == 'rnrdp' or m.startswith('rnrdp.')]\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_client_works_with_torch_blocked(server):
    code = (
        "import sys\n"
        "sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from rnrdp_client import PolicyClient\n"
        f"for url in ({server.http!r}, {server.zenoh!r}):\n"
        "    with PolicyClient(url, seed=1) as pc:\n"
        "        a = pc.act(np.zeros(4, np.float32))\n"
        "        assert a.shape == (2,) and a.dtype == np.float32\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


@pytest.mark.parametrize("wait", ["auto", "spin", "block"])
@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_contract(server, transport, wait, obs_seq, reference):
    url = server.http if transport == "http" else server.zenoh
    models = list_models(url)
    assert [m["name"] for m in models] == ["cli-rnrdp"]
    obs = obs_seq(6, seed=1)
    with PolicyClient(url, model=None, session_id=None, seed=4, timeout_s=10.0, wait=wait) as pc:
        assert CONTRACT_META <= set(pc.metadata) and pc.metadata["name"] == pc.model == "cli-rnrdp"
        assert pc.metadata["obs_dim"] == 4 and pc.metadata["buffer_size"] == 6
        got = []
        for i, o in enumerate(obs):
            a = pc.act(o)
            assert isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (2,)
            t = pc.last_timing
            assert {"rtt_ms", "queue_ms", "compute_ms", "nfe", "step"} <= set(t)
            assert t["step"] == i and t["nfe"] == (6 if i == 0 else 1)
            assert all(isinstance(t[k], float) for k in ("rtt_ms", "queue_ms", "compute_ms"))
            got.append(a)
        np.testing.assert_allclose(np.stack(got), reference(4, obs), **TOL)
        pc.reset()
        np.testing.assert_allclose(pc.act(obs[0]), got[0], **TOL)
        assert pc.last_timing["step"] == 0
        sid = pc.session_id
        # dict observations and float64 / list inputs work too
        pc.act({"state": obs[1].astype(np.float64), "camera": np.zeros((2, 3, 3), np.uint8)})
        pc.act(obs[2].tolist())
    # close() deleted the session
    with PolicyClient(url, session_id=sid, seed=4) as again:
        assert again.create()["step"] == 0  # the id is free again


def test_create_first_obs_then_loop(server, obs_seq, reference):
    obs = obs_seq(4, seed=2)
    with PolicyClient(server.http, seed=9) as pc:
        info = pc.create(first_obs=obs[0])
        assert info["nfe"] == 5
        got = [pc.act(o) for o in obs]
        assert pc.last_timing["nfe"] == 1
        np.testing.assert_allclose(np.stack(got), reference(9, obs), **TOL)
        info = pc.create(first_obs=obs[0])  # an existing session is reset
        assert info["step"] == 0
        np.testing.assert_allclose(pc.act(obs[0]), got[0], **TOL)


def test_explicit_session_id_and_seed_validation(server):
    with pytest.raises(ValueError):
        PolicyClient(server.http, session_id="has space")
    with pytest.raises(ValueError, match="wait must be one of"):
        PolicyClient(server.http, wait="busy")
    with pytest.raises(TypeError):
        PolicyClient(server.http, seed="1")
    with pytest.raises(ValueError):
        PolicyClient("ftp://x", seed=1)
    with PolicyClient(server.http, session_id="my-run.1", seed=2) as pc:
        pc.act(np.zeros(4))
        assert pc.info()["session_id"] == "my-run.1"


def test_errors(server):
    with pytest.raises(ModelNotFound, match="not served"):
        PolicyClient(server.http, model="missing")
    with PolicyClient(server.http) as pc:
        with pytest.raises(BadRequest) as ei:
            pc.act(np.zeros(3))
        assert ei.value.code == "invalid_obs" and "shape (4,)" in ei.value.message
        with pytest.raises(TypeError):
            pc.act(np.array(["a", "b", "c", "d"]))
        pc.act(np.zeros(4))
    assert issubclass(SessionLost, RnrdpError) and issubclass(BadRequest, RnrdpError)


def test_act_after_close_raises_and_opens_no_session(server):
    from rnrdp_client import ClientClosed
    from rnrdp_client.client import connect

    pc = PolicyClient(server.http, seed=4)
    pc.act(np.zeros(4))
    sid, model = pc.session_id, pc.model
    pc.close()
    pc.close()  # idempotent
    probe = connect(server.http)
    try:
        with pytest.raises(SessionLost):  # close() deleted it
            probe.get(model, sid)
        for call in (lambda: pc.act(np.zeros(4)), lambda: pc.create(), lambda: pc.reset(first_obs=np.zeros(4)),
                     pc.info, pc.health):
            with pytest.raises(ClientClosed, match=f"session {sid}\\) is closed; make a new PolicyClient"):
                call()
        with pytest.raises(SessionLost):  # and nothing opened it again
            probe.get(model, sid)
    finally:
        probe.close()
    assert issubclass(ClientClosed, RnrdpError)


@pytest.mark.parametrize("bad", ["127.0.0.1:28000", "localhost"])
def test_a_server_without_a_scheme_is_told_to_add_one(bad):
    with pytest.raises(ValueError, match=rf"server '{bad}' has no scheme: add http:// \(http://{bad}\).*zenoh:") as ei:
        PolicyClient(bad)
    assert "\n" not in str(ei.value)
    with pytest.raises(ValueError, match="no scheme"):
        list_models(bad)


def test_server_unavailable_names_the_url():
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with pytest.raises(ServerUnavailable) as ei:
        PolicyClient(url)
    assert url in str(ei.value) and "refused" in str(ei.value)
    with pytest.raises(ServerUnavailable):
        list_models(url)


@pytest.mark.parametrize("wait", ["auto", "spin", "block"])
def test_timeout_is_server_unavailable(wait):
    """A server that accepts but never answers: ServerUnavailable after timeout_s."""
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    url = f"http://127.0.0.1:{s.getsockname()[1]}"
    try:
        t0 = time.monotonic()
        with pytest.raises(ServerUnavailable, match="no reply within"):
            PolicyClient(url, timeout_s=0.5, wait=wait)
        assert time.monotonic() - t0 < 3
    finally:
        s.close()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_recovery_after_server_restart(ckpt, make_server, server_args, transport, obs_seq, reference):
    hport, zport = free_port(), free_port()
    args = server_args(ckpt, hport, zport)
    url = f"http://127.0.0.1:{hport}" if transport == "http" else f"zenoh:tcp/127.0.0.1:{zport}"
    obs = obs_seq(6, seed=3)
    srv = make_server(args)
    plain = PolicyClient(url, seed=5, timeout_s=3)
    healing = PolicyClient(url, seed=6, timeout_s=3, auto_recover=True)
    for o in obs[:3]:
        plain.act(o)
        healing.act(o)
    assert srv.stop() == 0
    with pytest.raises(ServerUnavailable):
        plain.act(obs[3])
    srv2 = make_server(args)
    deadline = time.monotonic() + 20
    while True:  # a Zenoh peer reconnects on its own schedule
        try:
            plain.act(obs[3])
            raise AssertionError("a restarted server cannot know the session")
        except SessionLost as e:
            assert e.reason == "unknown_session"
            break
        except ServerUnavailable:
            assert time.monotonic() < deadline, "the client never reached the restarted server"
            time.sleep(0.2)
    a = healing.act(obs[3])
    assert healing.recoveries == 1 and healing.last_timing["recovered"] and healing.last_timing["step"] == 0
    assert healing.last_timing["nfe"] == 6  # re-laddered on the current obs
    b = healing.act(obs[4])
    # the recovered session is a fresh one started on obs[3]
    np.testing.assert_allclose(np.stack([a, b]), reference(6, obs[3:5]), **TOL)
    # the plain client re-creates explicitly
    plain.create(first_obs=obs[3])
    np.testing.assert_allclose(plain.act(obs[3]), reference(5, obs[3:4])[0], **TOL)
    plain.close()
    healing.close()
    assert srv2.stop() == 0


def test_public_names():
    for name in ("PolicyClient", "list_models", "ServerUnavailable", "SessionLost", "BadRequest", "ModelNotFound",
                 "ClientClosed"):
        assert hasattr(rnrdp_client, name)


@pytest.fixture(scope="module")
def slow_server(ckpt, make_server, server_args):
    """Every forward takes 400 ms more: a call waits that long for its reply."""
    zport = free_port()
    srv = make_server(server_args(ckpt, 0, zport, extra=["--init", "noise", "--debug-forward-delay-ms", "400"]))
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    return srv


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_wait_modes_cpu_cost(slow_server, transport, obs_seq):
    """CPU burnt by one 400 ms act: "block" sleeps, "auto" polls for AUTO_SPIN_S only,
    "spin" polls for the whole call (the contrast shows the measurement sees polling)."""
    from rnrdp_client.client import AUTO_SPIN_S, usable_cores

    url = slow_server.http if transport == "http" else slow_server.zenoh
    o = obs_seq(1)[0]
    cpu = {}
    for wait in ("block", "auto", "spin"):
        with PolicyClient(url, seed=1, timeout_s=10.0, wait=wait) as pc:
            pc.create()
            c0, t0 = time.process_time(), time.perf_counter()
            pc.act(o)
            cpu[wait], wall = time.process_time() - c0, time.perf_counter() - t0
            assert wall >= 0.4, wall
    assert cpu["block"] < 0.05, cpu
    if usable_cores() > 1:
        assert cpu["auto"] < AUTO_SPIN_S + 0.06, cpu
        # a 400 ms spin burns ~0.4 s on an idle core; a loaded machine gives it a share of one
        # (0.16 s seen beside two trainings), still far above a sleeping call's ~0.002 s
        assert cpu["spin"] > max(0.1, 20 * cpu["block"]), cpu
    else:  # one core: "auto" never polls
        assert cpu["auto"] < 0.05, cpu


def test_auto_polls_on_spare_cores_only():
    """At most usable cores - 1 "auto" calls poll at once; the next one sleeps at once."""
    from rnrdp_client.client import AUTO_SPIN_S, _Poll, usable_cores

    held = []
    try:
        for _ in range(max(0, usable_cores() - 1)):
            p = _Poll("auto", 10.0).__enter__()
            assert p.seconds == AUTO_SPIN_S
            held.append(p)
        assert _Poll("auto", 10.0).seconds == 0.0
        assert _Poll("spin", 10.0).seconds == 10.0  # asked for explicitly: not rationed
        assert _Poll("block", 10.0).seconds == 0.0
    finally:
        for p in held:
            p.__exit__(None, None, None)
    if usable_cores() > 1:
        with _Poll("auto", 10.0) as p:  # the slots came back
            assert p.seconds == AUTO_SPIN_S
