"""The trimmed per-act path: the engine's steady-state act beside its full path, the Zenoh
key routes, and an act refused on a live session's own key changing nothing."""

from __future__ import annotations

import cProfile
import pstats

import numpy as np
import pytest

from rnrdp_client import list_models, wire
from rnrdp_client.protocol import key_session
from rnrdp_server.config import ServeConfig
from rnrdp_server.engine import ApiError, Engine, ServedModel
from rnrdp_server.testing import Waiter
from rnrdp_server.zenoh_transport import Routes

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def eng(policies):
    e = Engine([ServedModel("r", policies["tiny-rnrdp"]), ServedModel("d", policies["tinydp-dp-ddim8"])],
               ServeConfig(max_wait_ms=0))
    e.start()
    yield e
    e.stop()


def _act(e, sid, msg, **kw):
    r = Waiter()
    e.act(sid, msg, r, **kw)
    st, body = r.get()
    assert st == 200, body
    return body


def _snapshot(e, sid, owner=None):
    s = e._sessions.get(sid if owner is None else f"{owner}/{sid}")
    tensors = {k: v.clone() for k, v in s.state.to_tensors().items()}
    return e.get(sid, owner), s.busy, s.seed, tensors


def _same(a, b):
    (info_a, busy_a, seed_a, ten_a), (info_b, busy_b, seed_b, ten_b) = a, b
    info_a, info_b = dict(info_a), dict(info_b)
    info_a.pop("idle_s"), info_b.pop("idle_s")
    return (info_a == info_b and busy_a == busy_b and seed_a == seed_b and ten_a.keys() == ten_b.keys()
            and all(bool((ten_a[k] == ten_b[k]).all()) for k in ten_a))


def _refusal(fn):
    with pytest.raises(ApiError) as e:
        fn()
    return e.value.status, e.value.code, e.value.message


GOOD = np.linspace(-1, 1, 5).astype(np.float32)
BAD_MESSAGES = [
    {"obs": np.zeros(4, np.float32)},  # shape
    {"obs": np.array([0, np.nan, 0, 0, 0], np.float32)},
    {"obs": np.array([0, 0, np.inf, 0, 0], np.float32)},
    {"obs": np.array([0, 0, 0, 2e9, 0], np.float32)},  # beyond the bound
    {"obs": np.zeros(5, np.complex64)},  # dtype
    {"obs": ["a", "b", "c", "d", "e"]},
    {"obs": [True, False, True, False, True]},
    {"obs": {"image": np.zeros(3, np.uint8)}},  # a map without 'state'
    {"obs": GOOD, "seed": 6},  # another seed
    {"obs": GOOD, "seed": 5.5},
    {"obs": GOOD, "seed": True},
    {"obs": GOOD, "seed": 2**70},
    {"obs": GOOD, "model": "d"},  # another model
    {"obs": GOOD, "model": 5},
    {"obs": GOOD, "create": "no"},
    {"obs": GOOD, "frobnicate": 1},
    {"ob": GOOD},
    {1: GOOD},
    [GOOD],
    None,
]


@pytest.mark.parametrize("msg", BAD_MESSAGES, ids=range(len(BAD_MESSAGES)))
def test_every_refusal_on_a_live_session_is_the_full_paths_and_changes_nothing(eng, msg):
    _act(eng, "live", {"obs": GOOD, "model": "r", "seed": 5})
    before = _snapshot(eng, "live")
    got = _refusal(lambda: eng.act("live", msg, Waiter()))
    assert got == _refusal(lambda: eng._act_checked("live", msg, Waiter(), False, None, None))
    assert _same(before, _snapshot(eng, "live"))
    # under a key that names another model (Zenoh's address), too
    got = _refusal(lambda: eng.act("live", {"obs": GOOD}, Waiter(), model="d"))
    assert got[1] == "session_conflict" and got == _refusal(lambda: eng._act_checked("live", {"obs": GOOD}, Waiter(), False, None, "d"))
    assert _same(before, _snapshot(eng, "live"))


def test_a_busy_or_draining_session_is_refused_as_before(eng):
    _act(eng, "held", {"obs": GOOD, "model": "r", "seed": 2})
    s = eng._sessions.get("held")
    s.busy = True  # as while its act is in flight
    try:
        before = _snapshot(eng, "held")
        for msg in ({"obs": GOOD}, {"obs": np.zeros(3, np.float32)}):  # a bad obs is named before the busy session
            got = _refusal(lambda: eng.act("held", msg, Waiter()))
            assert got == _refusal(lambda: eng._act_checked("held", msg, Waiter(), False, None, None))
        assert got[1] == "invalid_obs" and _refusal(lambda: eng.act("held", {"obs": GOOD}, Waiter()))[1] == "session_busy"
        assert _same(before, _snapshot(eng, "held"))
    finally:
        s.busy = False
    eng.migrator.draining = True
    try:
        assert _refusal(lambda: eng.act("held", {"obs": GOOD}, Waiter()))[1] == "session_moving"
    finally:
        eng.migrator.draining = False
    assert _act(eng, "held", {"obs": GOOD})["step"] == 1


def test_steady_acts_skip_the_full_path_and_match_the_reference(eng, obs_seq, reference):
    obs = obs_seq(6, seed=90)
    got = [_act(eng, "steady", {"obs": obs[0], "model": "r", "seed": 9})["action"]]

    def calls(msg):
        prof = cProfile.Profile()
        r = Waiter()
        prof.enable()
        eng.act("steady", msg, r)
        prof.disable()
        st, body = r.get()
        assert st == 200, body
        got.append(body["action"])
        return {fn[2] for fn in pstats.Stats(prof).stats}

    for i, msg in enumerate(({"obs": obs[1]}, {"obs": obs[2], "model": "r", "seed": 9, "create": False},
                             {"obs": obs[3].astype(np.float64)})):  # float64: the checker's general path
        names = calls(msg)
        assert "_act_checked" not in names and "parse_act" not in names, names
        assert ("check_obs" in names) == (i == 2), names
    assert "_act_checked" in calls({"obs": obs[4], "seed": None, "model": None})  # explicit nulls: the full path
    names = calls({"obs": obs[5].tolist()})  # a list: the steady path, the obs through check_obs
    assert "_act_checked" not in names and "check_obs" in names, names
    want, _ = reference("tiny-rnrdp", 9, obs)
    np.testing.assert_allclose(np.stack(got), want, **TOL)


def test_the_steady_path_keeps_owners_apart(eng):
    _act(eng, "mine", {"obs": GOOD, "model": "r", "seed": 1}, owner="alice")
    for owner in (None, "bob"):  # the same id of another owner (or none) is another session
        body = _act(eng, "mine", {"obs": GOOD, "model": "r", "seed": 1}, owner=owner)
        assert body["step"] == 0
    assert _act(eng, "mine", {"obs": GOOD}, owner="alice")["step"] == 1


# -- Zenoh key routes ----------------------------------------------------------------------
def test_routes_parse_each_key_once_and_stay_bounded():
    r = Routes("rnrdp/m/session/", limit=4)
    assert r.of("rnrdp/m/session/abc/act") == ("act", "abc")
    assert r.of("rnrdp/m/session/abc/act") is r.of("rnrdp/m/session/abc/act")  # remembered
    assert r.of("rnrdp/m/session/create") == ("create", "")
    for op in ("reset", "get", "delete"):
        assert r.of(f"rnrdp/m/session/x/{op}") == (op, "x")
    assert len(r) <= 4
    for i in range(50):
        r.of(f"rnrdp/m/session/s{i}/act")
        assert len(r) <= 4
    n = len(r)
    for bad, words in (("rnrdp/m/session/abc/frob", "unknown operation 'frob'"),
                       ("rnrdp/m/session/a/b/act", "no operation at key"),
                       ("rnrdp/m/session/abc", "no operation at key"),
                       ("rnrdp/other/session/abc/act", "no operation at key")):
        e = r.of(bad)
        assert isinstance(e, ApiError) and e.code == "not_found" and e.status == 404 and words in e.message, (bad, e)
        assert r.of(bad) is not e  # a fresh refusal each time: refusals are not remembered
    assert len(r) == n


def test_a_refused_query_on_a_sessions_own_key_changes_nothing(server, obs_seq, reference):
    """The key of a live session (its route remembered after its acts) takes garbage bytes,
    an oversized or a bad observation, another seed: each refused as it always was, and the
    session goes on exactly as the reference."""
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    obs = obs_seq(4, seed=95)
    key = key_session("tiny-rnrdp", "zroute", "act")
    zs = zenoh.open(make_config(connect=[server.zenoh[len("zenoh:"):]], multicast_scouting=False))
    list_models(server.zenoh)  # routes are up

    def q(payload: bytes):
        for rep in zs.get(key, payload=payload, timeout=10):
            return (True, wire.decode(rep.ok.payload.to_bytes())) if rep.ok is not None else \
                (False, wire.decode(rep.err.payload.to_bytes()))
        raise AssertionError("no reply")

    try:
        ok, body = q(wire.encode({"obs": obs[0], "seed": 96}))
        assert ok, body
        got = [body["action"]]
        ok, body = q(wire.encode({"obs": obs[1], "create": False}))
        got.append(body["action"])
        for payload, code in ((b"\xc1 garbage", "malformed_body"), (wire.encode({"obs": np.zeros(2, np.float32)}), "invalid_obs"),
                              (wire.encode({"obs": obs[2], "seed": 97}), "session_conflict"),
                              (wire.encode({"obs": np.full(5, np.nan, np.float32)}), "invalid_obs")):
            ok, body = q(payload)
            assert not ok and body["error"]["code"] == code, body
        for o in obs[2:]:
            ok, body = q(wire.encode({"obs": o, "create": False}))
            assert ok, body
            got.append(body["action"])
        assert body["step"] == 3
    finally:
        zs.close()
    np.testing.assert_allclose(np.stack(got), reference("tiny-rnrdp", 96, obs)[0], **TOL)
