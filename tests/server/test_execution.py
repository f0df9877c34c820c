"""DP ``async`` / ``rtc`` and RNR-DP ``pipelined`` / ``lookahead`` served by a real ``rnrdp-serve``: the
same actions as in process, whoever shares the batch; background work that ends with its
session; bad settings refused at start in one line."""

from __future__ import annotations

import json
import threading
import time
import urllib.request

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint, build_policy
from rnrdp_client import PolicyClient
from rnrdp_server.cli import main
from rnrdp_server.testing import ServerProcess

D = 3


@pytest.fixture(scope="module")
def modes(ckpts):
    srv = ServerProcess([
        "--ckpt", ckpts["dp"], "--dp-samplers", "ddim8,ddim8-async,ddim8-rtc", "--dp-delay-steps", str(D),
        "--ckpt", ckpts["rnrdp"], "--rnrdp-modes", "relay,pipelined,lookahead,pipelined-lookahead",
        "--http", "127.0.0.1:0", "--precision", "fp32", "--torch-threads", "1",
    ]).start()
    yield srv
    assert srv.stop() == 0, srv.log_tail()


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def _reference(path: str, seed: int, obs: list, **kw) -> np.ndarray:
    pol = build_policy(load_checkpoint(path), compile=False, **kw)
    st, out = pol.new_state(seed), []
    with torch.inference_mode():
        for o in obs:
            a, _ = pol.act(st, torch.from_numpy(o)[None])
            out.append(a[0].numpy())
            while bool(pol.wants_background(st).any()):
                pol.forward(st)
    return np.stack(out)


def test_models_report_execution_and_delay(modes):
    ms = {m["name"]: m for m in _get(modes.http + "/models")["models"]}
    assert {n: ms[n]["execution"] for n in ms} == {
        "tinydp-dp-ddim8": "sync", "tinydp-dp-ddim8-async": "async", "tinydp-dp-ddim8-rtc": "rtc",
        "tiny-rnrdp": "relay", "tiny-rnrdp-pipelined": "pipelined", "tiny-rnrdp-lookahead": "lookahead",
        "tiny-rnrdp-pipelined-lookahead": "pipelined-lookahead"}
    for name in ("tiny-rnrdp-lookahead", "tiny-rnrdp-pipelined-lookahead"):
        assert (ms[name]["delay_steps"], ms[name]["delay_source"]) == (D, "given (--delay-steps)")
    rtc = ms["tinydp-dp-ddim8-rtc"]
    assert (rtc["delay_steps"], rtc["overlap"], rtc["rtc_beta"]) == (D, 7, 5.0)
    assert rtc["delay_source"] == "given (--delay-steps)"
    assert ms["tinydp-dp-ddim8-async"]["overlap"] is None and "delay_steps" not in ms["tinydp-dp-ddim8"]


@pytest.mark.parametrize("model,kw", [
    ("tinydp-dp-ddim8-async", dict(sampler="ddim", num_inference_steps=8, execution="async", delay_steps=D)),
    ("tinydp-dp-ddim8-rtc", dict(sampler="ddim", num_inference_steps=8, execution="rtc", delay_steps=D)),
    ("tiny-rnrdp-pipelined", dict(execution="pipelined")),
    ("tiny-rnrdp-lookahead", dict(execution="lookahead", lookahead=D)),
    ("tiny-rnrdp-pipelined-lookahead", dict(execution="pipelined-lookahead", lookahead=D)),
])
def test_served_actions_equal_in_process_with_company(modes, ckpts, obs_seq, model, kw):
    """Three sessions act at once (their forwards and background jobs share batches); each
    gets exactly what it gets alone in process."""
    path = ckpts["dp"] if model.startswith("tinydp") else ckpts["rnrdp"]
    obs = {s: obs_seq(20, seed=s) for s in (11, 12, 13)}
    got, waits = {}, {}

    def drive(seed):
        with PolicyClient(modes.http, model=model, seed=seed) as pc:
            acts, nfe = [], []
            for o in obs[seed]:
                acts.append(pc.act(o))
                nfe.append(pc.last_timing["nfe"])
                time.sleep(0.02)  # a 50 Hz control period: the background forwards run meanwhile
            got[seed], waits[seed] = np.stack(acts), nfe

    threads = [threading.Thread(target=drive, args=(s,)) for s in obs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for s in obs:
        np.testing.assert_allclose(got[s], _reference(path, s, obs[s], **kw), rtol=1e-5, atol=1e-5)
        assert max(waits[s][1:]) < 8, waits  # every later chunk was (at least partly) computed in the background


@pytest.mark.parametrize("model", ["tinydp-dp-ddim8-async", "tinydp-dp-ddim8-rtc", "tiny-rnrdp-pipelined",
                                   "tiny-rnrdp-pipelined-lookahead"])
def test_given_time_the_background_work_is_never_waited_for(modes, obs_seq, model):
    with PolicyClient(modes.http, model=model, seed=3) as pc:
        nfe = []
        for o in obs_seq(11, seed=3):  # DP: the next chunk starts at act 5 and is switched to at act 8
            pc.act(o)
            nfe.append(pc.last_timing["nfe"])
            time.sleep(0.15)  # several times what a chunk of the tiny model takes, guided or not
    assert nfe[0] == 8 and nfe[1:] == [0] * 10, nfe


@pytest.fixture(scope="module")
def slow(ckpts):
    """Async DP whose every forward takes 300 ms: a chunk's background work lasts 2.4 s, a
    quiet session expires after 0.6 s."""
    srv = ServerProcess([
        "--ckpt", f"slow={ckpts['dp']}:ddim8-async", "--dp-delay-steps", "7", "--forward-delay-ms", "300",
        "--session-ttl-s", "0.6", "--http", "127.0.0.1:0", "--torch-threads", "1",
    ]).start()
    yield srv
    assert srv.stop() == 0, srv.log_tail()


def _background(srv) -> tuple[int, int]:
    h = _get(srv.http + "/healthz")
    return h["background_jobs"]["slow"], h["forwards"]["slow"]


def _start_background(srv, sid: str) -> PolicyClient:
    pc = PolicyClient(srv.http, model="slow", seed=1, session_id=sid)
    pc.act(np.zeros(5, np.float32))  # the first chunk, waited for (8 forwards)
    pc.act(np.zeros(5, np.float32))  # 7 actions left <= d: the next chunk starts in the background
    assert pc.last_timing["nfe"] == 0
    assert _background(srv)[0] == 1
    return pc


def _settles(srv, timeout=3.0) -> tuple[int, int]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        jobs, fwd = _background(srv)
        if jobs == 0:
            return jobs, fwd
        time.sleep(0.02)
    return _background(srv)


def test_delete_cancels_background_work(slow):
    pc = _start_background(slow, "quiet-delete")
    _, before = _background(slow)
    pc.close()  # deletes the session
    jobs, after = _settles(slow)
    time.sleep(0.5)
    assert jobs == 0 and _background(slow)[1] - before <= 1  # at most the forward already running


def test_ttl_expiry_cancels_background_work(slow):
    pc = _start_background(slow, "quiet-ttl")
    _, before = _background(slow)
    time.sleep(2.6)  # past the TTL and the janitor's round, and past the chunk's 2.4 s had it gone on
    jobs, after = _background(slow)
    assert jobs == 0 and after - before < 8, (before, after)  # the chunk's 8 forwards did not all run
    pc.close()


@pytest.mark.parametrize("argv,msg", [
    (["--ckpt", "{dp}", "--dp-samplers", "ddim8-fast"], "unknown sampler 'ddim8-fast'"),
    (["--ckpt", "{rnrdp}:ddim8-async"], "async and rtc are Diffusion Policy executions"),
    (["--ckpt", "{dp}:pipelined"], "is an RNR-DP execution"),
    (["--ckpt", "{dp}:ddim8-rtc", "--rtc-overlap", "16"], "overlap=16 must be in [delay_steps="),
    (["--ckpt", "{dp}:ddim8-async", "--dp-delay-steps", "9"], "delay_steps=9 must be in [1, 7]"),
    (["--ckpt", "{dp}:ddim8-async", "--dp-delay-steps", "soon"], "--delay-steps expects auto or an int"),
    (["--ckpt", "{rnrdp}", "--rnrdp-modes", "relay,async"], "--rnrdp-modes expects relay, pipelined, lookahead and/or pipelined-lookahead"),
    (["--ckpt", "{dp}:ddim8", "--dp-latency-steps", "8"], "--dp-latency-steps 8: latency_steps=8 must be an int in [0, 7]"),
    (["--ckpt", "{dp}:ddim8-async", "--dp-latency-steps", "5", "--dp-delay-steps", "3"],
     "delay_steps=3 must be in [1, 2] for T_p=16, T_o=2, T_a=8, latency_steps=5"),
    (["--ckpt", "{dp}", "--dp-latency-steps", "-1"], "--dp-latency-steps expects auto or an int >= 0, got '-1'"),
    (["--ckpt", "{dp}", "--dp-latency-steps", "soon"], "--dp-latency-steps expects auto or an int >= 0, got 'soon'"),
    (["--ckpt", "{dp}:ddim8-async", "--expected-sessions", "0"], "--expected-sessions expects an int in [1, 4096], got 0"),
    (["--ckpt", "{dp}:ddim8-async", "--delay-slack-steps", "-1"], "--delay-slack-steps expects an int in [0, 64], got -1"),
])
def test_bad_settings_are_one_line_at_start(ckpts, capsys, argv, msg):
    argv = [a.format(**ckpts) for a in argv] + ["--http", "127.0.0.1:0", "--precision", "fp32"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err


def test_a_dp_latency_shift_is_served_and_reported(ckpts, obs_seq):
    """--dp-latency-steps 2: every DP execution serves the plan two steps after each act's
    observation, exactly as in process; RNR-DP is not touched."""
    srv = ServerProcess(["--ckpt", ckpts["dp"], "--dp-samplers", "ddim8,ddim8-async", "--dp-delay-steps", "3",
                         "--dp-latency-steps", "2", "--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0",
                         "--precision", "fp32", "--torch-threads", "1"]).start()
    try:
        ms = {m["name"]: m for m in _get(srv.http + "/models")["models"]}
        assert ms["tinydp-dp-ddim8"]["latency_steps"] == ms["tinydp-dp-ddim8-async"]["latency_steps"] == 2
        assert ms["tinydp-dp-ddim8"]["latency_source"] == "given (--dp-latency-steps)"
        assert "latency_steps" not in ms["tiny-rnrdp"]
        obs = obs_seq(20, seed=21)
        for name, kw in (("tinydp-dp-ddim8", {}), ("tinydp-dp-ddim8-async", dict(execution="async", delay_steps=3))):
            pol = build_policy(load_checkpoint(ckpts["dp"]), compile=False, sampler="ddim", num_inference_steps=8, **kw)
            pol.set_latency(2)
            st, want = pol.new_state(4), []
            with torch.inference_mode():
                for o in obs:
                    want.append(pol.act(st, torch.from_numpy(o)[None])[0][0].numpy())
                    while bool(pol.wants_background(st).any()):
                        pol.forward(st)
            with PolicyClient(srv.http, model=name, seed=4) as pc:
                got = np.stack([pc.act(o) for o in obs])
            np.testing.assert_allclose(got, np.stack(want), rtol=1e-5, atol=1e-5)
    finally:
        assert srv.stop() == 0, srv.log_tail()


@pytest.mark.parametrize("spec,kw", [
    ("dp:ddim8-rtc", dict(sampler="ddim", num_inference_steps=8, execution="rtc", delay_steps=D)),
    ("rnrdp:pipelined", dict(execution="pipelined")),
])
def test_a_restart_mid_background_continues_bit_identically(ckpts, obs_seq, tmp_path, spec, kw):
    """SIGTERM while a chunk (or relay step) is owed in the background: the drained record
    holds the unfinished work, the next server restores it, and the session's actions are
    exactly an uninterrupted twin's."""
    from rnrdp_server.testing import free_port

    key, mode = spec.split(":")
    obs = obs_seq(24, seed=9)
    want = _reference(ckpts[key], 5, obs, **kw)
    port, sdir = free_port(), tmp_path / "state"
    args = ["--ckpt", f"m={ckpts[key]}:{mode}", "--dp-delay-steps", str(D), "--http", f"127.0.0.1:{port}",
            "--state-dir", str(sdir), "--precision", "fp32", "--torch-threads", "1"]
    srv = ServerProcess(args + ["--forward-delay-ms", "100"]).start()  # the owed work is still running at SIGTERM
    got = []
    with PolicyClient(srv.http, model="m", seed=5, retry_s=60) as pc:
        for o in obs[:6]:  # act 5 starts DP's next chunk (3 actions left); every act owes a relay step
            got.append(pc.act(o))
        assert _get(srv.http + "/healthz")["background_jobs"]["m"] == 1
        assert srv.stop() == 0, srv.log_tail()
        srv = ServerProcess(args).start()
        try:
            for o in obs[6:]:
                got.append(pc.act(o))
            assert pc.recoveries == 0 and pc.last_timing["step"] == 23
        finally:
            srv.stop()
    np.testing.assert_array_equal(np.stack(got), want)
