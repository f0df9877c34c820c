"""Restarts that lose nothing (``rnrdp-serve --state-dir``), on real servers.

A SIGTERM drains the server: the acts in flight finish, every session is written to the
state dir, and the next server restores them; a client's next act continues the session
with actions bit-identical to an uninterrupted twin's, at one NFE (no re-laddering).
Corrupt and foreign state files are skipped with a log line.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient
from rnrdp_server.testing import ServerProcess, free_port

ARGS = ["--precision", "fp32", "--torch-threads", "1"]


def _serve(ckpt: str, port: int, state_dir: Path | None, *extra: str) -> ServerProcess:
    args = ["--ckpt", ckpt, "--http", f"127.0.0.1:{port}", *ARGS, *extra]
    if state_dir is not None:
        args += ["--state-dir", str(state_dir)]
    return ServerProcess(args).start()


def test_a_restart_with_a_state_dir_continues_every_session_bit_identically(ckpts, obs_seq, reference, tmp_path):
    obs = obs_seq(40, seed=7)
    # the in-process policy is the twin never interrupted: the sessions act in turn, so every
    # forward runs at B = 1 as it does in process (and fp32: bit for bit)
    want = {seed: reference("tiny-rnrdp", seed, obs)[0] for seed in (3, 4)}
    port, sdir = free_port(), tmp_path / "state"
    srv = _serve(ckpts["rnrdp"], port, sdir)
    clients = {seed: PolicyClient(srv.http, seed=seed, retry_s=60) for seed in want}
    got = {seed: [] for seed in want}
    try:
        for o in obs[:20]:
            for seed, pc in clients.items():
                got[seed].append(pc.act(o))
        assert srv.stop() == 0, srv.log_tail()
        files = sorted(sdir.glob("*.state"))
        assert len(files) == 2, files
        assert all(0 < f.stat().st_size < 64 * 1024 for f in files)
        srv = _serve(ckpts["rnrdp"], port, sdir)
        assert list(sdir.glob("*.state")) == []  # taken: a later restart cannot restore a stale copy
        assert "restored 2 session(s)" in srv.log_tail()
        for o in obs[20:]:
            for seed, pc in clients.items():
                got[seed].append(pc.act(o))
                assert pc.last_timing["nfe"] == 1 and not pc.last_timing["recovered"]
        for seed, pc in clients.items():
            assert pc.last_timing["step"] == 39
            assert pc.recoveries == 0
            np.testing.assert_array_equal(np.stack(got[seed]), want[seed])
    finally:
        for pc in clients.values():
            pc.close()
        srv.stop()


def test_sigterm_finishes_the_acts_in_flight_then_saves(ckpts, obs_seq, tmp_path):
    """Acts in flight when SIGTERM arrives are answered (not refused), and what they did
    is in the saved state: the restored sessions go on from the step after them."""
    obs = obs_seq(30, seed=8)
    port, sdir = free_port(), tmp_path / "state"
    srv = _serve(ckpts["rnrdp"], port, sdir, "--debug-forward-delay-ms", "150")
    n = 6
    clients = [PolicyClient(srv.http, seed=10 + i, retry_s=60) for i in range(n)]
    try:
        for pc in clients:
            pc.act(obs[0])
        steps: list[int] = []
        errors: list[Exception] = []

        def one(pc):
            try:
                pc.act(obs[1])
                steps.append(pc.last_timing["step"])
            except Exception as e:  # noqa: BLE001
                errors.append(e)

        threads = [threading.Thread(target=one, args=(pc,)) for pc in clients]
        for t in threads:
            t.start()
        time.sleep(0.05)  # the acts are in the worker now
        srv.proc.send_signal(15)
        for t in threads:
            t.join(60)
        assert srv.proc.wait(30) == 0, srv.log_tail()
        assert errors == [] and sorted(steps) == [1] * n
        assert len(list(sdir.glob("*.state"))) == n
        srv = _serve(ckpts["rnrdp"], port, sdir)
        for pc in clients:
            pc.act(obs[2])
            assert pc.last_timing["step"] == 2 and pc.last_timing["nfe"] == 1
    finally:
        for pc in clients:
            pc.close()
        srv.stop()


def test_corrupt_and_foreign_state_files_are_skipped_with_one_line_each(ckpts, obs_seq, tmp_path):
    obs = obs_seq(5, seed=9)
    sdir = tmp_path / "state"
    port = free_port()
    srv = _serve(ckpts["dp"], port, sdir)  # another model's session: foreign to the RNR-DP server
    with PolicyClient(srv.http, seed=1, retry_s=30) as pc:
        pc.act(obs[0])
        assert srv.stop() == 0
    (foreign,) = sdir.glob("*.state")
    (sdir / ("0" * 40 + ".state")).write_bytes(b"\x93garbage that is no state record")
    import pickle

    (sdir / ("1" * 40 + ".state")).write_bytes(pickle.dumps({"format": "rnrdp-session-state"}))
    srv = _serve(ckpts["rnrdp"], port, sdir)
    try:
        log = srv.log_tail(20000)
        skipped = [ln for ln in log.splitlines() if "skipped" in ln and "state file" in ln]
        assert len(skipped) == 3, log
        assert any("does not serve" in ln for ln in skipped)
        assert foreign.exists()  # another server's file is left for it
        assert not (sdir / ("0" * 40 + ".state")).exists() and (sdir / ("0" * 40 + ".rejected")).exists()
        with PolicyClient(srv.http, seed=2) as pc:  # and the server serves
            assert pc.act(obs[1]).shape == (3,)
    finally:
        srv.stop()


def test_a_state_file_of_other_weights_is_refused(ckpts, obs_seq, tmp_path):
    """Same model name, other weights: the buffer means something else there."""
    from rnrdp_server.testing import make_checkpoint

    other = make_checkpoint(tmp_path / "tiny-other.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=8, seed=5)
    obs = obs_seq(5, seed=9)
    sdir, port = tmp_path / "state", free_port()
    srv = _serve(ckpts["rnrdp"], port, sdir)
    with PolicyClient(srv.http, seed=1, retry_s=30) as pc:
        pc.act(obs[0])
        sid = pc.session_id
        assert srv.stop() == 0
    srv = _serve(other, port, sdir)
    try:
        assert "other weights or settings" in srv.log_tail(20000)
        with PolicyClient(srv.http, seed=1, session_id=sid) as pc:
            pc.act(obs[1])
            assert pc.last_timing["step"] == 0  # a new session, not the foreign state
    finally:
        srv.stop()


def test_state_dir_that_cannot_be_used_is_one_line(ckpts, tmp_path):
    import subprocess

    from rnrdp_server.testing import serve_command

    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = subprocess.run(serve_command() + ["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--state-dir", str(blocker / "sub")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert err and err[-1].startswith("rnrdp-serve: error: --state-dir") and "Traceback" not in r.stderr, r.stderr[-2000:]


def test_no_state_dir_keeps_the_old_stop(ckpts, tmp_path):
    """Without --state-dir a SIGTERM stops at once and writes nothing anywhere."""
    srv = _serve(ckpts["rnrdp"], 0, None)
    t0 = time.monotonic()
    assert srv.stop() == 0
    assert time.monotonic() - t0 < 10
    assert os.listdir(tmp_path) == []


def test_a_zenoh_only_server_restarted_under_a_new_id_is_found_again(ckpts, obs_seq, reference, tmp_path):
    """No HTTP, a fresh replica id per process (the default): after the restart the
    client's replica no longer answers, ``locate`` finds the restored session on the new
    one, and the episode goes on there without re-laddering."""
    from rnrdp_server.testing import ZenohRouter

    obs = obs_seq(30, seed=12)
    want = reference("tiny-rnrdp", 21, obs)[0]
    sdir = tmp_path / "state"
    with ZenohRouter() as router:
        def zsrv():
            return ServerProcess(["--ckpt", ckpts["rnrdp"], "--no-http", "--zenoh", "--zenoh-mode", "client",
                                  "--zenoh-connect", router.endpoint, "--state-dir", str(sdir), *ARGS]).start()

        srv = zsrv()
        pc = PolicyClient(f"zenoh:{router.endpoint}", seed=21, zenoh_mode="client", retry_s=60)
        try:
            got = [pc.act(o) for o in obs[:15]]
            first = pc.replica_id
            assert srv.stop() == 0, srv.log_tail()
            srv = zsrv()
            assert srv.replica != first
            got += [pc.act(o) for o in obs[15:]]
            assert pc.replica_id == srv.replica and pc.recoveries == 0 and pc.last_timing["step"] == 29
            (o,) = pc.outages
            assert not o["session_recreated"]
            np.testing.assert_array_equal(np.stack(got), want)
        finally:
            pc.close()
            srv.stop()
