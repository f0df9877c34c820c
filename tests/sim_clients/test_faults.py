"""``rnrdp-client`` rides out a server killed with SIGKILL and restarted mid-episode, and
gives up with a one-line reason when the server stays away longer than ``--retry-s``."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from conftest import ROOT, _exe, run_cli, sim_env  # noqa: E402

from rnrdp_server.testing import ServerProcess, free_port, metric  # noqa: E402

STEPS = 80


def _acts(srv: ServerProcess) -> float:
    try:
        return metric(srv.http, "rnrdp_requests_total", op="act", status="200", transport="http")
    except OSError:
        return 0.0


def test_rnrdp_client_finishes_the_episode_across_a_kill_9_and_restart(ckpt_dir, tmp_path):
    port = free_port()
    args = ["--ckpt", f"relocate={ckpt_dir / 'relocate.pt'}", "--http", f"127.0.0.1:{port}", "--torch-threads", "1",
            "--debug-forward-delay-ms", "30"]  # slow forwards: the episode lasts a few seconds
    srv = ServerProcess(args, env=sim_env()).start()
    out = tmp_path / "run"
    client = subprocess.Popen(
        [_exe("rnrdp-client"), "--env", "Relocate", "--server", f"http://127.0.0.1:{port}", "--model", "relocate",
         "--episodes", "1", "--max-steps", str(STEPS), "--seed", "3", "--out", str(out), "--no-plots", "--no-progress",
         "--retry-s", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=sim_env(),
    )
    again = None
    try:
        deadline = time.monotonic() + 120
        while _acts(srv) < 20:  # mid-episode: a quarter of it done
            assert client.poll() is None, client.communicate()
            assert time.monotonic() < deadline, "the client never got going"
            time.sleep(0.05)
        srv.kill()
        time.sleep(1.0)
        again = ServerProcess(args, env=sim_env()).start()
        stdout, stderr = client.communicate(timeout=180)
    finally:
        if client.poll() is None:
            client.kill()
        srv.kill()
    try:
        assert client.returncode == 0, stderr[-3000:]
        rep = json.loads((out / "report.json").read_text())
        (ep,) = rep["runs"][0]["episodes"]
        assert ep["length"] == STEPS  # the episode was finished, not cut short
        o = rep["outages"]
        assert o["count"] == 1 and o["sessions_recreated"] == 1 and o["recoveries"] == 1, o
        assert o["seconds_lost"] >= 1.0 and o["events"][0]["op"] == "act" and o["events"][0]["failed_attempts"] >= 1
        assert rep["settings"]["retry_s"] == 60
        assert "server outages ridden out: 1 (" in stdout and "1 session(s) re-created" in stdout
        assert _acts(again) >= 1  # the rest of the episode was served by the restarted server
    finally:
        assert again.stop() == 0, again.log_tail()


def test_rnrdp_client_gives_up_after_retry_s_with_one_line():
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens
    t0 = time.monotonic()
    r = run_cli(["--env", "Relocate", "--server", url, "--episodes", "1", "--max-steps", "5", "--retry-s", "1",
                 "--no-progress", "--no-plots"])
    assert r.returncode == 5, r.stderr
    assert "gave up after 1." in r.stderr and "(retry_s=1)" in r.stderr and "connection refused" in r.stderr
    assert "Traceback" not in r.stderr and r.stderr.startswith("rnrdp-client: cannot use the policy server")
    assert time.monotonic() - t0 < 60
    bad = run_cli(["--env", "Relocate", "--server", url, "--retry-s", "-1"])
    assert bad.returncode == 2 and "--retry-s must be >= 0" in bad.stderr
