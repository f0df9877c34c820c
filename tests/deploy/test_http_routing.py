"""deploy/nginx-rnrdp.conf: nginx in front of two replicas keeps every session on the
replica that holds it, by the replica id at the front of the server-named session id.

Runs where nginx is installed (``apt-get install nginx-light``); the rule itself is
documented in deploy/README.md for any other proxy.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from rnrdp_client import PolicyClient
from rnrdp_client.replicas import replica_of
from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint, metric

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)

pytestmark = pytest.mark.skipif(NGINX is None, reason="nginx is not installed")


def _nginx(tmp: Path, port: int, a: int, b: int) -> subprocess.Popen:
    site = (DEPLOY / "nginx-rnrdp.conf").read_text()
    site = site.replace("127.0.0.1:8001", f"127.0.0.1:{a}").replace("127.0.0.1:8002", f"127.0.0.1:{b}")
    site = site.replace("listen 127.0.0.1:8000", f"listen 127.0.0.1:{port}")
    (tmp / "rnrdp.conf").write_text(site)
    (tmp / "nginx.conf").write_text(
        f"worker_processes 1;\nerror_log {tmp}/error.log;\npid {tmp}/nginx.pid;\nevents {{ worker_connections 256; }}\n"
        f"http {{\n  access_log off;\n  client_body_buffer_size 4m;\n  client_body_temp_path {tmp};\n  proxy_temp_path {tmp};\n"
        f"  fastcgi_temp_path {tmp};\n  uwsgi_temp_path {tmp};\n  scgi_temp_path {tmp};\n  include {tmp}/rnrdp.conf;\n}}\n"
    )
    proc = subprocess.Popen([NGINX, "-p", str(tmp), "-c", str(tmp / "nginx.conf"), "-g", "daemon off;"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 20
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"nginx did not start: {proc.stdout.read()} {(tmp / 'error.log').read_text()}")
            time.sleep(0.05)


def _acts(srv: ServerProcess) -> float:
    return metric(srv.http, "rnrdp_requests_total", op="act", status="200", transport="http")


def test_nginx_routes_every_request_of_a_session_to_its_replica(tmp_path):
    ckpt = make_checkpoint(tmp_path / "t.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=4)
    pa, pb, proxy_port = free_port(), free_port(), free_port()
    common = ["--ckpt", ckpt, "--torch-threads", "1"]
    a = ServerProcess([*common, "--http", f"127.0.0.1:{pa}", "--replica-id", "gpu1"]).start()
    b = ServerProcess([*common, "--http", f"127.0.0.1:{pb}", "--replica-id", "gpu2"]).start()
    nginx = _nginx(tmp_path, proxy_port, pa, pb)
    try:
        url = f"http://127.0.0.1:{proxy_port}"
        clients = [PolicyClient(url, seed=i) for i in range(6)]
        for pc in clients:
            pc.create(first_obs=np.zeros(5, np.float32))
        owners = [replica_of(pc.session_id) for pc in clients]
        assert set(owners) == {"gpu1", "gpu2"}, owners  # the creates were spread over both
        for t in range(5):
            for pc in clients:
                pc.act(np.full(5, 0.1 * t, np.float32))
                assert pc.last_timing["replica_id"] == replica_of(pc.session_id)  # answered by the owner
            for pc in clients:
                assert pc.info()["step"] == t + 1  # GET /session/<id> reaches the owner too
        want = {"gpu1": 5.0 * owners.count("gpu1"), "gpu2": 5.0 * owners.count("gpu2")}
        assert {"gpu1": _acts(a), "gpu2": _acts(b)} == want  # no act went to the other replica
        for pc in clients:
            pc.reset(first_obs=np.zeros(5, np.float32))
            pc.close()  # DELETE reaches the owner
        for srv in (a, b):
            h = PolicyClient(srv.http).health()
            assert h["sessions"] == 0 and h["replica_id"] == srv.replica
    finally:
        nginx.terminate()
        nginx.wait(10)
        assert a.stop() == 0, a.log_tail()
        assert b.stop() == 0, b.log_tail()


def test_rolling_restart_behind_nginx_loses_no_session(tmp_path):
    """Two replicas sharing one --state-dir behind nginx, 16 sessions under load, each
    replica SIGTERMed and started again in turn: 0 failed acts, 0 re-ladders, and every
    session's actions bit-identical to the in-process policy's (--max-batch 1: every
    forward at B = 1, as in process)."""
    import torch

    from rnrdp.checkpoint import load_policy
    from rnrdp_server.testing import ActingClient

    ckpt = make_checkpoint(tmp_path / "t.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=4)
    ports = {"gpu1": free_port(), "gpu2": free_port()}
    proxy_port, sdir = free_port(), tmp_path / "state"

    def replica(rid: str) -> ServerProcess:
        return ServerProcess(["--ckpt", ckpt, "--torch-threads", "1", "--precision", "fp32", "--max-batch", "1",
                              "--http", f"127.0.0.1:{ports[rid]}", "--replica-id", rid, "--state-dir", str(sdir)]).start()

    reps = {rid: replica(rid) for rid in ports}
    nginx = _nginx(tmp_path, proxy_port, ports["gpu1"], ports["gpu2"])
    rng = np.random.default_rng(0)
    loops = [ActingClient(f"http://127.0.0.1:{proxy_port}", 500 + i, rng.normal(size=(4000, 5)).astype(np.float32),
                          0.03, retry_s=60) for i in range(16)]
    logs = {}
    try:
        for lp in loops:
            lp.start()
        time.sleep(0.7)
        for rid in ("gpu1", "gpu2"):
            assert reps[rid].stop(timeout=30) == 0, reps[rid].log_tail()
            logs[rid] = reps[rid].log_tail(20000)
            reps[rid] = replica(rid)
            time.sleep(0.7)
        ActingClient.stop_all(loops, close=False)
    finally:
        ActingClient.stop_all(loops)
        nginx.terminate()
        nginx.wait(10)
        for srv in reps.values():
            srv.stop()
    for rid, log in logs.items():
        assert "drained:" in log and " 0 lost" in log, log[-3000:]
    policy = load_policy(ckpt)
    for lp in loops:
        assert lp.errors == [], lp.errors[:1]
        n = len(lp.actions)
        assert n > 20 and lp.steps == list(range(n))
        assert lp.nfes[1:] == [1] * (n - 1) and lp.pc.recoveries == 0
        st = policy.new_state(lp.seed)
        with torch.no_grad():
            want = np.stack([policy.act(st, torch.from_numpy(o[None]))[0][0].numpy() for o in lp.obs[:n]])
        np.testing.assert_array_equal(np.stack(lp.actions), want)
    assert list(sdir.glob("*.state")) == []  # every session is held by a replica again, none left behind
