"""In-process pieces: ``--ckpt`` spec syntax, model loading, and the batching engine."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from rnrdp_server.cli import build_parser, load_models, main
from rnrdp_server.config import (
    ServeConfig,
    SpecError,
    default_name,
    parse_action_horizons,
    parse_ckpt_spec,
    parse_sampler,
    parse_samplers,
)
from rnrdp_server.engine import ApiError, Engine, ServedModel
from rnrdp_server.testing import Waiter

TOL = dict(rtol=1e-5, atol=1e-5)


# -- spec syntax ---------------------------------------------------------------------------
def test_ckpt_spec_syntax():
    s = parse_ckpt_spec("relocate.pt")
    assert (s.path, s.name, s.sampler) == ("relocate.pt", None, None)
    s = parse_ckpt_spec("fast=/a/b/dp.pt:ddim8")
    assert (s.path, s.name, s.sampler.suffix) == ("/a/b/dp.pt", "fast", "ddim8")
    s = parse_ckpt_spec("dp.pt:DDPM")
    assert s.sampler.kind == "ddpm" and s.sampler.policy_kwargs() == {"sampler": "ddpm"}
    assert parse_sampler("ddim4").policy_kwargs() == {"sampler": "ddim", "num_inference_steps": 4}
    s = parse_ckpt_spec("/weird:path/x.pt")  # a colon not followed by a sampler stays in the path
    assert s.path == "/weird:path/x.pt" and s.sampler is None
    assert [x.suffix for x in parse_samplers("ddpm, ddim8,ddim2")] == ["ddpm", "ddim8", "ddim2"]
    for bad in ("", "bad name=x.pt", "=x.pt", "n=:ddim8"):
        with pytest.raises(SpecError):
            parse_ckpt_spec(bad)
    for bad in ("ddim0", "euler", "ddim"):
        with pytest.raises(SpecError):
            parse_sampler(bad)
    with pytest.raises(SpecError):
        parse_samplers("ddpm,ddpm")
    assert default_name("Relocate", "rnrdp", None) == "relocate-rnrdp"
    assert default_name("PushT", "dp", parse_sampler("ddim8")) == "pusht-dp-ddim8"
    # a camera policy does not take its task's state policy's name
    assert default_name("Door", "rnrdp", None, obs_mode="rgb") == "door-rgb-rnrdp"
    assert default_name("Door", "dp", parse_sampler("ddim8"), obs_mode="rgbd") == "door-rgbd-dp-ddim8"


def test_load_models_names_and_shared_network(ckpts):
    ms = load_models([parse_ckpt_spec(ckpts["rnrdp"]), parse_ckpt_spec(ckpts["dp"])], "ddpm,ddim8", "cpu", "ladder")
    by = {m.name: m for m in ms}
    assert set(by) == {"tiny-rnrdp", "tinydp-dp-ddpm", "tinydp-dp-ddim8"}
    assert by["tinydp-dp-ddpm"].policy.model is by["tinydp-dp-ddim8"].policy.model  # loaded once
    assert by["tinydp-dp-ddpm"].policy.net is by["tinydp-dp-ddim8"].policy.net  # compiled once
    assert all(m.metadata()["compiled"] for m in ms)
    eager = load_models([parse_ckpt_spec(ckpts["dp"])], "ddpm,ddim8", "cpu", "ladder", compile=False)
    assert not any(m.metadata()["compiled"] or m.policy.net is not m.policy.model for m in eager)
    assert by["tinydp-dp-ddim8"].metadata()["num_inference_steps"] == 8
    ms = load_models([parse_ckpt_spec(f"a={ckpts['dp']}:ddim2"), parse_ckpt_spec(f"b={ckpts['dp']}:ddpm")], "ddpm", "cpu", "ladder")
    assert [m.name for m in ms] == ["a", "b"] and ms[0].policy.num_inference_steps == 2
    ms = load_models([parse_ckpt_spec(ckpts["rnrdp"])], "ddpm", "cpu", "noise")
    assert ms[0].metadata()["first_act_nfe"] == 1 and ms[0].metadata()["init"] == "noise"
    with pytest.raises(SpecError, match="no sampler"):
        load_models([parse_ckpt_spec(f"{ckpts['rnrdp']}:ddim8")], "ddpm", "cpu", "ladder")
    # NAME= of a file served as several models is their stem
    assert [m.name for m in load_models([parse_ckpt_spec(f"x={ckpts['dp']}")], "ddpm,ddim8", "cpu", "ladder")] == [
        "x-ddpm", "x-ddim8"]
    with pytest.raises(SpecError, match="named"):
        load_models([parse_ckpt_spec(ckpts["rnrdp"]), parse_ckpt_spec(ckpts["rnrdp"])], "ddpm", "cpu", "ladder")
    # --dp-action-horizon: one network, each (sampler, T_a); the checkpoint's own T_a keeps the plain name
    ms = load_models([parse_ckpt_spec(ckpts["rnrdp"]), parse_ckpt_spec(ckpts["dp"])], "ddpm,ddim8", "cpu", "ladder",
                     action_horizons=[1, 8])
    by = {m.name: m for m in ms}
    assert set(by) == {"tiny-rnrdp", "tinydp-dp-ddpm", "tinydp-dp-ddim8", "tinydp-dp-ddpm-ta1", "tinydp-dp-ddim8-ta1"}
    assert {by[n].policy.cfg.action_horizon for n in ("tinydp-dp-ddpm-ta1", "tinydp-dp-ddim8-ta1")} == {1}
    assert len({id(m.policy.model) for m in ms if m.policy.cfg.kind == "dp"}) == 1
    assert by["tinydp-dp-ddim8-ta1"].metadata()["nfe_per_action"] == 8.0
    with pytest.raises(SpecError, match=r"--dp-action-horizon 16: .*action_horizon = 17 > pred_horizon=16"):
        load_models([parse_ckpt_spec(ckpts["dp"])], "ddim8", "cpu", "ladder", action_horizons=[15, 16])
    ms = load_models([parse_ckpt_spec(f"x={ckpts['dp']}:ddim8")], "ddpm", "cpu", "ladder", action_horizons=[1, 8])
    assert [(m.name, m.policy.cfg.action_horizon) for m in ms] == [("x-ddim8-ta1", 1), ("x-ddim8", 8)]
    for bad in ("0", "a", "", "1,,x", "2,2"):
        with pytest.raises(SpecError, match="--dp-action-horizon"):
            parse_action_horizons(bad)
    assert parse_action_horizons(None) is None and parse_action_horizons("8, 1") == [8, 1]


def test_cli_reports_bad_arguments(tmp_path, capsys):
    assert main(["--ckpt", str(tmp_path / "missing.pt"), "--http", "127.0.0.1:0"]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert main(["--ckpt", "x.pt", "--no-http"]) == 2
    assert main(["--ckpt", "x.pt", "--http", "nonsense"]) == 2
    capsys.readouterr()
    assert main(["--ckpt", "x.pt", "--cpu-shards", "0", "--http", "127.0.0.1:0"]) == 2
    assert "shards=0" in capsys.readouterr().err
    assert main(["--ckpt", "x.pt", "--max-wait-frac", "1.5", "--http", "127.0.0.1:0"]) == 2
    assert "max_wait_frac=1.5" in capsys.readouterr().err
    help_text = build_parser().format_help()
    for flag in ("--forward-delay-ms", "--debug-forward-delay-ms", "--dp-samplers", "--zenoh-connect", "--zenoh-listen", "--session-ttl-s",
                 "--max-sessions", "--max-body-bytes", "--max-batch", "--max-wait-ms", "--max-wait-frac", "--no-inline",
                 "--cpu-shards", "--min-shard"):
        assert flag in help_text


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-serve: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def test_cli_device_errors_are_one_line(ckpts, capsys, monkeypatch):
    base = ["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0"]
    assert main([*base, "--device", "gpu"]) == 2
    assert "--device expects auto, cpu, cuda or cuda:N, got 'gpu'" in _one_line(capsys)
    assert main([*base, "--device", "mps"]) == 2
    assert "got 'mps'" in _one_line(capsys)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main([*base, "--device", "cuda"]) == 2
    assert "--device cuda: CUDA is not available" in _one_line(capsys)
    assert main([*base, "--device", "cuda:1"]) == 2
    assert "use --device cpu" in _one_line(capsys)


@pytest.mark.parametrize("rid", ["has.dot", "", "x" * 65, "sp ace"])
def test_cli_bad_replica_id_is_one_line(ckpts, capsys, rid):
    assert main(["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--replica-id", rid]) == 2
    assert f"--replica-id {rid!r} must match [A-Za-z0-9_-]{{1,64}}" in _one_line(capsys)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_serve_device_cuda_on_a_cpu_torch_exits_in_one_line(ckpts):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "rnrdp_server.cli", "--ckpt", ckpts["rnrdp"], "--device", "cuda",
                        "--http", "127.0.0.1:0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().startswith("rnrdp-serve: error: --device cuda: CUDA is not available"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_busy_port_is_reported_before_the_models_load(tmp_path, capsys):
    import socket

    with socket.socket() as busy:
        busy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        # the checkpoint does not even exist: the port is checked first
        assert main(["--ckpt", str(tmp_path / "missing.pt"), "--http", f"127.0.0.1:{port}"]) == 2
        err = _one_line(capsys)
        assert f"--http 127.0.0.1:{port}: cannot listen there: the port is in use" in err
        assert "checkpoint" not in err


ADVANCED = {"--switch-interval-ms", "--no-fast-path", "--forward-delay-ms", "--min-shard", "--cpu-shards",
            "--torch-threads", "--max-wait-frac", "--no-inline"}


def test_help_puts_the_advanced_knobs_in_their_own_group():
    p = build_parser()
    groups = {g.title: {a.option_strings[0] for a in g._group_actions} for g in p._action_groups}
    adv = [t for t in groups if t and t.startswith("advanced")]
    assert len(adv) == 1 and groups[adv[0]] == ADVANCED
    for title, flags in groups.items():
        if title != adv[0]:
            assert not flags & ADVANCED, title
    assert all(a.help for a in p._actions)  # every option says what it does
    text = p.format_help()
    assert text.index("advanced (") > text.index("--max-body-bytes")  # after the everyday options


def test_dp_is_served_with_ddim8_unless_told_otherwise(ckpts):
    args = build_parser().parse_args(["--ckpt", ckpts["dp"]])
    assert args.dp_samplers == "ddim8"
    ms = load_models([parse_ckpt_spec(ckpts["dp"])], args.dp_samplers, "cpu", "ladder")
    assert [m.name for m in ms] == ["tinydp-dp-ddim8"] and ms[0].policy.num_inference_steps == 8
    args = build_parser().parse_args(["--ckpt", ckpts["dp"], "--dp-samplers", "ddpm,ddim8"])  # ddpm: one flag away
    ms = load_models([parse_ckpt_spec(ckpts["dp"])], args.dp_samplers, "cpu", "ladder")
    assert [m.name for m in ms] == ["tinydp-dp-ddpm", "tinydp-dp-ddim8"]


def test_debug_shows_the_traceback(tmp_path, capsys):
    with pytest.raises(SpecError, match="nothing to serve on"):
        main(["--ckpt", "x.pt", "--no-http", "--debug"])
    with pytest.raises(SpecError, match="--device expects"):
        main(["--ckpt", "x.pt", "--device", "gpu", "--debug"])
    assert main(["--ckpt", "x.pt", "--device", "gpu"]) == 2
    assert _one_line(capsys).startswith("rnrdp-serve: error: --device expects")


# -- engine --------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=[1, 2], ids=["one-forward", "two-shards"])
def engine(policies, request):
    """With ``shards=2`` a forward of 4 sessions runs as two parallel 2-session shards."""
    eng = Engine(
        [ServedModel("r", policies["tiny-rnrdp"]), ServedModel("d", policies["tinydp-dp-ddim8"])],
        ServeConfig(max_batch=4, max_wait_ms=0, shards=request.param, min_shard=2),
    )
    eng.start()
    yield eng
    eng.stop()


def _act(eng, sid, obs, owner=None, **kw):
    w = Waiter()
    eng.act(sid, {"obs": obs, **kw}, w, owner=owner)
    return w


def test_engine_batches_sessions_in_different_phases(engine, obs_seq, reference):
    """Sessions that are laddering, relaying and new share forwards; results unchanged.
    With max_batch=4 and 7 sessions, the scheduler must split and prioritise."""
    obs = {i: obs_seq(5, seed=200 + i) for i in range(7)}
    # sessions 0-2 start first and reach the relaying phase
    for i in range(3):
        _act(engine, f"e{i}", obs[i][0], model="r", seed=i).get()
    got = {i: [] for i in range(7)}
    for k in range(1, 5):
        ws = {i: _act(engine, f"e{i}", obs[i][k], model="r", seed=i) for i in range(3)}
        if k == 1:  # four new sessions ladder while the first three relay
            for i in range(3, 7):
                ws[i] = _act(engine, f"e{i}", obs[i][0], model="r", seed=i)
        elif k > 1:
            for i in range(3, 7):
                ws[i] = _act(engine, f"e{i}", obs[i][k - 1], model="r", seed=i)
        for i, w in ws.items():
            st, body = w.get()
            assert st == 200, body
            assert body["timing"]["batch"] <= 4
            got[i].append(body["action"])
    for i in range(3):
        want, _ = reference("tiny-rnrdp", i, obs[i])
        np.testing.assert_allclose(np.stack(got[i]), want[1:], **TOL)
    for i in range(3, 7):
        want, _ = reference("tiny-rnrdp", i, obs[i][:4])
        np.testing.assert_allclose(np.stack(got[i]), want, **TOL)


def test_shards_split_big_forwards_and_change_nothing(policies, obs_seq, reference):
    """8 concurrent sessions, shards=2: forwards of 8 run as two parallel shards of 4; every
    session's actions equal its solo run."""
    eng = Engine([ServedModel("r", policies["tiny-rnrdp"])], ServeConfig(max_batch=8, max_wait_ms=50, shards=2, min_shard=4))
    assert eng.runners["r"]._groups(list(range(8))) == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert eng.runners["r"]._groups(list(range(7))) == [list(range(7))]  # a shard of 3 < min_shard
    eng.start()
    try:
        obs = {i: obs_seq(6, seed=400 + i) for i in range(8)}
        got, batches = {i: [] for i in range(8)}, []
        for k in range(6):
            ws = {i: _act(eng, f"s{i}", obs[i][k], seed=40 + i) for i in range(8)}
            for i, w in ws.items():
                st, body = w.get()
                assert st == 200, body
                got[i].append(body["action"])
                batches.append(body["timing"]["batch"])
        for i in range(8):
            np.testing.assert_allclose(np.stack(got[i]), reference("tiny-rnrdp", 40 + i, obs[i])[0], **TOL)
        assert max(batches) == 8
    finally:
        eng.stop()


def test_batching_wait_grows_with_the_forward_time(policies):
    """Two closed loops, one 5 ms slower to come back: with max_wait_ms=0 the worker waits
    only when the wait is a fraction of a (slow, 40 ms) forward, and then they share it."""

    def mean_batch(frac: float) -> float:
        eng = Engine(
            [ServedModel("r", policies["tiny-rnrdp"])],
            ServeConfig(max_batch=4, max_wait_ms=0, max_wait_frac=frac, forward_delay_ms=40),
        )
        eng.start(warmup=False)
        sizes: list[int] = []

        def loop(sid: str, think_s: float):
            for k in range(12):
                st, body = _act(eng, sid, np.full(5, k, np.float32), seed=1).get()
                assert st == 200, body
                if k >= 2:  # past laddering
                    sizes.append(body["timing"]["batch"])
                time.sleep(think_s)

        try:
            _act(eng, "a", np.zeros(5, np.float32), seed=1).get()
            _act(eng, "b", np.zeros(5, np.float32), seed=1).get()
            ts = [threading.Thread(target=loop, args=("a", 0.0)), threading.Thread(target=loop, args=("b", 0.005))]
            for t in ts:
                t.start()
            for t in ts:
                t.join(60)
        finally:
            eng.stop()
        return sum(sizes) / len(sizes)

    assert ServeConfig().max_wait_frac > 0
    shared = mean_batch(0.5)  # wait up to 20 ms after a 40 ms forward
    alone = mean_batch(0.0)  # never wait: the late loop misses the forward the other starts
    assert shared >= 1.7 and alone <= 1.4, (shared, alone)
    with pytest.raises(ValueError, match="max_wait_frac"):
        ServeConfig(max_wait_frac=2.0)


def test_engine_refusals_change_nothing(engine, obs_seq, reference):
    obs = obs_seq(3, seed=300)
    st, body = _act(engine, "keep", obs[0], model="r", seed=5).get()
    assert st == 200
    for bad in ({"obs": [1.0]}, {"obs": obs[1], "seed": 6}, {"obs": obs[1], "model": "d"}, {"ob": 1}, [1, 2]):
        with pytest.raises(ApiError):
            engine.act("keep", bad, Waiter())
    with pytest.raises(ApiError) as ei:
        engine.act("bad id!", {"obs": obs[0]}, Waiter())
    assert ei.value.code == "invalid_id"
    st, body = _act(engine, "keep", obs[1]).get()
    st2, body2 = _act(engine, "keep", obs[2]).get()
    want, _ = reference("tiny-rnrdp", 5, obs)
    np.testing.assert_allclose(np.stack([body["action"], body2["action"]]), want[1:], **TOL)
    assert engine.get("keep")["step"] == 3


def test_engine_eviction(policies):
    eng = Engine([ServedModel("r", policies["tiny-rnrdp"])], ServeConfig(session_ttl_s=0.05, max_wait_ms=0))
    eng.start(warmup=False)
    try:
        st, body = _act(eng, "old", np.zeros(5, np.float32)).get()
        assert st == 200

        deadline = time.monotonic() + 5
        while eng.session_count() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert eng.session_count() == 0
        with pytest.raises(ApiError) as ei:
            eng.act("old", {"obs": np.zeros(5, np.float32)}, Waiter())
        assert ei.value.code == "session_evicted" and ei.value.status == 410
        w = Waiter()
        eng.create({"session_id": "old"}, w)
        assert w.get()[0] == 201  # an explicit create revives the id
    finally:
        eng.stop()


def test_engine_eviction_is_per_owner(policies):
    """An evicted session's 410 goes to its owner only; any other owner sees the id as never
    made (404) and may create its own under it."""
    eng = Engine([ServedModel("r", policies["tiny-rnrdp"])], ServeConfig(session_ttl_s=0.05, max_wait_ms=0))
    eng.start(warmup=False)
    try:
        assert _act(eng, "old", np.zeros(5, np.float32), owner="alice").get()[0] == 200
        deadline = time.monotonic() + 5
        while eng.session_count() and time.monotonic() < deadline:
            time.sleep(0.02)
        for owner, code in (("alice", "session_evicted"), ("bob", "unknown_session"), (None, "unknown_session")):
            with pytest.raises(ApiError) as ei:
                eng.get("old", owner)
            assert ei.value.code == code, owner
        assert _act(eng, "old", np.zeros(5, np.float32), owner="bob").get()[0] == 200  # bob's own
        assert [x["session_id"] for x in eng.sessions("bob")["sessions"]] == ["old"] and eng.sessions("alice")["sessions"] == []
    finally:
        eng.stop()


def test_engine_forward_failure_is_contained(policies):
    """A forward that raises answers 500 to its batch and the worker keeps serving."""
    pol = policies["tiny-rnrdp"]

    class Flaky:
        def __init__(self, inner):
            self.inner, self.fail = inner, True

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def forward(self, state):
            if self.fail:
                self.fail = False
                raise RuntimeError("boom")
            return self.inner.forward(state)

    eng = Engine([ServedModel("r", Flaky(pol))], ServeConfig(max_wait_ms=0))
    eng.start(warmup=False)
    try:
        st, body = _act(eng, "f", np.zeros(5, np.float32)).get()
        assert st == 500 and body["error"]["code"] == "internal_error" and "boom" in body["error"]["message"]
        st, body = _act(eng, "f", np.zeros(5, np.float32)).get()
        assert st == 200 and body["nfe"] == 8 and body["step"] == 0  # the session started over
    finally:
        eng.stop()


def test_state_is_off_the_shared_batch(engine, obs_seq):
    """Each idle session holds only its own B=1 tensors (no view into a batch)."""
    for i in range(4):
        _act(engine, f"m{i}", obs_seq(1, seed=i)[0], model="r", seed=i)
    time.sleep(0.5)
    s = engine._sessions["m0"]
    for name in ("buffer", "obs", "head"):
        t = getattr(s.state, name)
        assert t.shape[0] == 1 and t.untyped_storage().nbytes() == t.nbytes, name
    assert torch.is_tensor(s.state.buffer)


def test_engine_serves_one_nfe_acts_before_laddering_ones(policies):
    """max_batch=2 with three sessions laddering (8 NFEs each): a relaying session's act
    rides in the next forward instead of waiting for the ladders."""
    eng = Engine([ServedModel("r", policies["tiny-rnrdp"])], ServeConfig(max_batch=2, max_wait_ms=0, forward_delay_ms=10))
    eng.start(warmup=False)
    try:
        assert _act(eng, "relay", np.zeros(5, np.float32), seed=1).get()[0] == 200
        order = []
        lock = threading.Lock()

        def recorder(name):
            w = Waiter()

            def done(st, body):
                with lock:
                    order.append(name)
                w(st, body)

            return w, done

        ws = []
        for i in range(3):
            w, d = recorder(f"ladder{i}")
            eng.act(f"ladder{i}", {"obs": np.zeros(5, np.float32), "seed": 10 + i}, d)
            ws.append(w)
        w, d = recorder("relay")
        eng.act("relay", {"obs": np.ones(5, np.float32)}, d)
        st, body = w.get()
        assert st == 200 and body["nfe"] == 1
        for x in ws:
            assert x.get()[0] == 200
        assert order[0] == "relay", order
        assert body["timing"]["queue_ms"] < 8 * 10, body["timing"]
    finally:
        eng.stop()


def test_multicast_scouting_default_follows_endpoints():
    from rnrdp_server.args import _multicast

    p = build_parser()
    assert _multicast(p.parse_args(["--ckpt", "x", "--zenoh"])) is True
    assert _multicast(p.parse_args(["--ckpt", "x", "--zenoh", "--zenoh-listen", "tcp/127.0.0.1:1"])) is False
    assert _multicast(p.parse_args(["--ckpt", "x", "--zenoh", "--zenoh-connect", "tcp/h:1", "--zenoh-multicast"])) is True
    assert _multicast(p.parse_args(["--ckpt", "x", "--zenoh", "--zenoh-no-multicast"])) is False
    with pytest.raises(SpecError):
        _multicast(p.parse_args(["--ckpt", "x", "--zenoh-multicast", "--zenoh-no-multicast"]))


class CountingWaiter(Waiter):
    """A done callback that also counts its calls (the engine promises exactly one)."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def __call__(self, status, body):
        self.calls += 1
        super().__call__(status, body)


def test_every_job_is_answered_once_whatever_path_it_takes(engine, obs_seq, reference):
    """Creates that ladder, acts that relay, DP acts popped from the queue without a forward
    and new sessions, all at once through max_batch=4: one reply each, and the summaries'
    phase and counters are the policies' own (laddering -> relaying, chunk queue)."""
    obs = {i: obs_seq(3, seed=700 + i) for i in range(6)}
    for i in range(2):  # two relaying sessions, two DP sessions with a full queue
        assert _act(engine, f"r{i}", obs[i][0], model="r", seed=i).get()[0] == 200
        assert _act(engine, f"d{i}", obs[i][0], model="d", seed=i).get()[0] == 200
    ws = {}
    for i in range(2):
        ws[f"r{i}"] = w = CountingWaiter()
        engine.act(f"r{i}", {"obs": obs[i][1]}, w)
        ws[f"d{i}"] = w = CountingWaiter()
        engine.act(f"d{i}", {"obs": obs[i][1]}, w)
    for i in (2, 3):  # creates with a first observation: they ladder, then report
        ws[f"p{i}"] = w = CountingWaiter()
        engine.create({"session_id": f"p{i}", "model": "r", "seed": i, "obs": obs[i][0]}, w)
    for i in (4, 5):  # brand-new sessions whose first act ladders
        ws[f"n{i}"] = w = CountingWaiter()
        engine.act(f"n{i}", {"obs": obs[i][0], "model": "r", "seed": i}, w)
    replies = {k: w.get() for k, w in ws.items()}
    time.sleep(0.2)  # a second, wrong answer would come in by now
    assert {k: w.calls for k, w in ws.items()} == {k: 1 for k in ws}
    for k, (st, body) in replies.items():
        assert st == (201 if k.startswith("p") else 200), (k, body)
    for i in range(2):
        np.testing.assert_allclose(replies[f"r{i}"][1]["action"], reference("tiny-rnrdp", i, obs[i][:2])[0][1], **TOL)
        assert replies[f"d{i}"][1]["nfe"] == 0  # popped from the chunk queue
    for k in ("p2", "p3"):
        body = replies[k][1]
        assert body["nfe"] == 7 and body["phase"] == "relaying" and body["warmup_left"] == 0 and body["busy"] is False
    for i in (4, 5):
        assert replies[f"n{i}"][1]["nfe"] == 8
        np.testing.assert_allclose(replies[f"n{i}"][1]["action"], reference("tiny-rnrdp", i, obs[i][:1])[0][0], **TOL)
    d = engine.get("d0")
    assert d["phase"] == "chunk" and d["denoise_step"] == 0 and d["queue_left"] == engine.runners["d"].policy.cfg.action_horizon - 2
    fresh = _act(engine, "p9", obs[0][0], model="r", seed=9)
    fresh.get()
    engine.reset("p9", {}, CountingWaiter())
    assert engine.get("p9")["phase"] == "fresh" and "warmup_left" not in engine.get("p9")
    for k in [*ws, "p9"]:
        engine.delete(k)
