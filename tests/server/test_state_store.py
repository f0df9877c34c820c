"""The state record and the state directory, in process: a record round-trips a session
exactly; every field that does not fit is refused with its name; nothing is unpickled;
the directory writes atomically and gives each file to one taker."""

from __future__ import annotations

import os
import pickle
import threading

import numpy as np
import pytest
import torch

from rnrdp_client import wire
from rnrdp_server.engine import Engine, ServedModel
from rnrdp_server.config import ServeConfig
from rnrdp_server.state_store import (
    FORMAT,
    StateDir,
    StateError,
    check_record,
    model_fingerprint,
    parse_record,
    session_record,
)


@pytest.fixture(scope="module")
def policy(ckpts):
    from rnrdp.checkpoint import load_policy

    return load_policy(ckpts["rnrdp"])


def _done():
    box = {}
    ev = threading.Event()

    def done(status, body):
        box["r"] = (status, body)
        ev.set()

    return done, ev, box


def _engine(policy, tmp_path, rid: str) -> Engine:
    eng = Engine([ServedModel("tiny-rnrdp", policy)], ServeConfig(replica_id=rid, state_dir=str(tmp_path), inline=False))
    eng.start(warmup=False)
    return eng


def _act(eng: Engine, sid: str, obs: np.ndarray, seed: int = 1) -> dict:
    done, ev, box = _done()
    eng.act(sid, {"obs": obs, "seed": seed}, done)
    assert ev.wait(30)
    status, body = box["r"]
    assert status == 200, body
    return body


def test_a_drained_session_continues_bit_identically_in_another_engine(policy, tmp_path):
    obs = np.random.default_rng(0).normal(size=(12, 5)).astype(np.float32)
    twin = _engine(policy, tmp_path / "twin", "twin")
    want = [_act(twin, "s", o)["action"] for o in obs]
    twin.stop()
    a = _engine(policy, tmp_path / "dir", "ea")
    got = [_act(a, "s", o)["action"] for o in obs[:6]]
    out = a.drain()
    a.stop()
    assert out["saved"] == 1 and out["lost"] == 0 and out["handed_off"] == 0
    b = _engine(policy, tmp_path / "dir", "eb")  # another replica id: the file is an orphan it restores
    assert b.get("s")["step"] == 6
    got += [_act(b, "s", o)["action"] for o in obs[6:]]
    b.stop()
    np.testing.assert_array_equal(np.stack(got), np.stack(want))


def test_a_draining_engine_refuses_new_work_and_changes_nothing(policy, tmp_path):
    eng = _engine(policy, tmp_path, "ed")
    try:
        _act(eng, "s", np.zeros(5, np.float32))
        eng.migrator.draining = True
        from rnrdp_server.errors import ApiError

        with pytest.raises(ApiError) as ei:
            eng.act("s", {"obs": np.zeros(5, np.float32)}, lambda *a: None)
        assert ei.value.code == "session_moving" and ei.value.status == 503
        with pytest.raises(ApiError) as ei:
            eng.create({"model": "tiny-rnrdp"}, lambda *a: None)
        assert ei.value.code == "shutting_down"
        assert eng.get("s")["step"] == 1  # a read is still answered, and the refusals changed nothing
        assert eng.health()["status"] == "draining"
    finally:
        eng.stop()


def _record(policy, **over) -> bytes:
    st = policy.new_state(3)
    fields = {k: v.numpy() for k, v in st.to_tensors().items()}
    kw = dict(session_id="s1", owner=None, model="tiny-rnrdp", fingerprint=model_fingerprint(policy), seed=3, step=0,
              nfe_total=0, created_at=0.0, holder="r", state=fields)
    kw.update(over)
    return session_record(**kw)


def _template(policy):
    return {k: v.numpy() for k, v in policy.new_state(0).to_tensors().items()}


def test_record_checks_name_what_does_not_fit(policy):
    fp = model_fingerprint(policy)
    rec = check_record(parse_record(_record(policy)), "tiny-rnrdp", fp, _template(policy))
    assert rec.session_id == "s1" and rec.seed == 3
    with pytest.raises(StateError, match="other weights"):
        check_record(parse_record(_record(policy, fingerprint="0" * 64)), "tiny-rnrdp", fp, _template(policy))
    with pytest.raises(StateError, match="model 'other'"):
        check_record(parse_record(_record(policy, model="other")), "tiny-rnrdp", fp, _template(policy))
    st = {k: v.numpy() for k, v in policy.new_state(3).to_tensors().items()}
    st["buffer"] = np.zeros((1, 2, 3), np.float32)
    with pytest.raises(StateError, match="'buffer'.*float32 \\(1, 2, 3\\)"):
        check_record(parse_record(_record(policy, state=st)), "tiny-rnrdp", fp, _template(policy))
    st = {k: v.numpy() for k, v in policy.new_state(3).to_tensors().items()}
    st["buffer"] = np.full_like(st["buffer"], np.nan)
    with pytest.raises(StateError, match="NaN"):
        check_record(parse_record(_record(policy, state=st)), "tiny-rnrdp", fp, _template(policy))
    st.pop("buffer")
    with pytest.raises(StateError, match="fields"):
        check_record(parse_record(_record(policy, state=st)), "tiny-rnrdp", fp, _template(policy))


@pytest.mark.parametrize("over,why", [
    (dict(session_id="a/b"), "'session_id' 'a/b' is not a valid session id"),  # would reach into owner a's ids
    (dict(session_id=".."), "not a valid session id"),
    (dict(session_id=""), "not a valid session id"),
    (dict(owner="al ice"), "'owner' 'al ice' is not a valid API key name"),
    (dict(owner="a/b"), "not a valid API key name"),
])
def test_a_record_holds_a_valid_id_and_owner(policy, over, why):
    """Every way into the session table checks ids as a create does (the engine's per-act
    path takes a session found there as validly named)."""
    with pytest.raises(StateError, match=why):
        parse_record(_record(policy, **over))
    assert parse_record(_record(policy, session_id="r1.abc", owner="alice"))["owner"] == "alice"


@pytest.mark.parametrize("data,why", [
    (b"", "not a state record"),
    (b"\xc1", "not a state record"),
    (pickle.dumps({"format": FORMAT}), "not a state record"),
    (wire.encode({"format": "something-else"}), "format"),
    (wire.encode({"format": FORMAT, "version": 99}), "version 99"),
    (wire.encode({"format": FORMAT, "version": 1, "session_id": 5}), "'session_id' must be a string"),
])
def test_garbage_is_refused_without_unpickling(data, why):
    with pytest.raises(StateError, match=why):
        parse_record(data)


def test_a_file_goes_to_exactly_one_taker(tmp_path):
    d1, d2 = StateDir(tmp_path, "r1"), StateDir(tmp_path, "r2")
    d1.write("owner/s", b"x" * 100)
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary name is gone after the rename
    got = []
    barrier = threading.Barrier(8)

    def take(d):
        barrier.wait()
        got.append(d.take("owner/s"))

    threads = [threading.Thread(target=take, args=(d1 if i % 2 else d2,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got, key=lambda x: x is None) == [b"x" * 100] + [None] * 7
    assert os.listdir(tmp_path) == []


def test_announcements_follow_the_process(tmp_path):
    d = StateDir(tmp_path, "me")
    assert d.alive("me") is None
    d.announce("serving")
    assert d.alive("me") == "serving"  # this process is alive
    (tmp_path / "dead.replica").write_text('{"pid": 999999999, "host": "%s", "state": "draining"}' % os.uname().nodename)
    assert d.alive("dead") is None  # a pid of this host that is gone
    d.announce(None)
    assert d.alive("me") is None


def test_fingerprint_changes_with_the_weights(policy):
    fp = model_fingerprint(policy)
    assert model_fingerprint(policy) == fp  # a digest: the same weights, the same value
    with torch.no_grad():
        p = next(policy.model.parameters())
        saved = p.clone()
        p.add_(1.0)
        try:
            assert model_fingerprint(policy) != fp
        finally:
            p.copy_(saved)
    assert model_fingerprint(policy) == fp
