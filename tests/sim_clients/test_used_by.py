"""The README's used-by lines, run word for word from the main environment: ``rnrdp-serve``
of a shipped checkpoint on the address the client defaults to (127.0.0.1:8000), and
``rnrdp-client --env PushChair``, which re-runs itself in ``.venv-ms2`` and writes the
stand-in chairs to a cache folder on first use (a fresh ``XDG_CACHE_HOME`` here).

The bare line runs 100 episodes, so it is stopped with Ctrl-C once it has acted (which also
shows that the signal reaches the ManiSkill2 client); the README's short line runs to its
report.  Without ``.venv-ms2`` the client says in one line which command makes it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from rnrdp_server.testing import ServerProcess

from rnrdp_sim.envs import MS2_RERUN_VAR, MS2_VENV_VAR
from rnrdp_sim.ms2_assets import CACHE_SWITCH

pytestmark = pytest.mark.sim  # a ManiSkill2 simulator driven by the CLI, beside a real server

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
VENV_BIN = Path(sys.executable).parent
MS2_CLIENT = ROOT / ".venv-ms2" / "bin" / "rnrdp-client"
DEFAULT_SERVER = "http://127.0.0.1:8000"  # rnrdp-serve's --http and rnrdp-client's --server defaults
RERUN_NOTICE = "re-running this command with"
STANDIN_NOTICE = "using the project's stand-in assets, written once to"


def used_by_lines() -> list[str]:
    text = README.read_text()
    m = re.search(r"<!-- used-by -->\n```bash\n(.*?)```", text, re.DOTALL)
    assert m, "README.md has no ```bash block right after <!-- used-by -->"
    return [ln.split("#", 1)[0].strip() for ln in m.group(1).splitlines() if ln.split("#", 1)[0].strip()]


def user_env(cache: Path) -> dict[str, str]:
    """A shell with ``.venv/bin`` first on PATH, none of the variables that would steer
    the re-run or the assets, and its own cache folder."""
    env = {k: v for k, v in os.environ.items()
           if k not in (MS2_RERUN_VAR, MS2_VENV_VAR, CACHE_SWITCH, "MS2_ASSET_DIR", "RNRDP_API_KEY")}
    env.update(PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}", XDG_CACHE_HOME=str(cache),
               OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def health() -> dict:
    with urllib.request.urlopen(f"{DEFAULT_SERVER}/healthz", timeout=5) as r:
        return json.loads(r.read())


def one_line_error(r: subprocess.CompletedProcess) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def lines() -> list[str]:
    found = used_by_lines()
    assert "rnrdp-client --env PushChair" in found, found  # the mission's line, exactly
    return found


@pytest.fixture(scope="module")
def served(lines):
    if not MS2_CLIENT.exists():
        pytest.skip(".venv-ms2 is absent: run scripts/setup-ms2.sh to run ManiSkill2 from the README's lines")
    with socket.socket() as s:
        # as uvicorn binds: the last run's connections in TIME_WAIT do not hold the port
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", 8000))
        except OSError as e:
            pytest.skip(f"127.0.0.1:8000, the address the README's lines use, is taken ({e})")
    (serve,) = [ln for ln in lines if ln.startswith("rnrdp-serve ")]
    # the README's paths are relative to the checkout; ServerProcess starts in the cwd
    with contextlib.chdir(ROOT):
        srv = ServerProcess(shlex.split(serve)[1:], env={**os.environ, "OMP_NUM_THREADS": "1"}).start()
    try:
        assert srv.http == DEFAULT_SERVER, srv.ready_line
        yield srv
    finally:
        srv.stop()


def test_used_by_lines_run_as_typed(served, lines, tmp_path):
    cache, work = tmp_path / "cache", tmp_path / "work"
    work.mkdir()  # the user's folder: no ./data there, and runs/ lands there
    env = user_env(cache)
    model = health()["models"][0]
    base = health()["forwards"][model]

    bare = shlex.split("rnrdp-client --env PushChair")
    # a background job's SIGINT is ignored from its shell on; a terminal's foreground one is not
    proc = subprocess.Popen(bare, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        # the ladder (f forwards) and some acts of the first episode
        while health()["forwards"][model] - base < 64:
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "the bare line did not act within 120 s"
            time.sleep(0.2)
        # the same process is now .venv-ms2's client: the command was exec'd, not wrapped
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")
        assert str(MS2_CLIENT).encode() in cmdline, cmdline
        assert health()["sessions"] == 1
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, err[-3000:]
    assert err.count(RERUN_NOTICE) == 1 and f"{RERUN_NOTICE} {MS2_CLIENT}" in err, err[-3000:]
    notes = [ln for ln in err.splitlines() if STANDIN_NOTICE in ln]
    assert len(notes) == 1 and str(cache / "rnrdp" / "ms2-assets") in notes[0], err[-3000:]
    assert "rnrdp-client: interrupted" in err and "Traceback" not in err, err[-3000:]
    assert (cache / "rnrdp" / "ms2-assets" / "partnet_mobility" / "meta" / "info_chair_rnrdp_standin.json").is_file()
    t0 = time.monotonic()
    while health()["sessions"] and time.monotonic() - t0 < 5:  # Ctrl-C closed its server session
        time.sleep(0.1)
    assert health()["sessions"] == 0

    (short,) = [ln for ln in lines if ln.startswith("rnrdp-client ") and "--out" in ln]
    words = shlex.split(short)
    r = subprocess.run(words, cwd=work, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stderr.count(RERUN_NOTICE) == 1, r.stderr[-3000:]
    assert STANDIN_NOTICE not in r.stderr, "the cached stand-ins were written again"
    assert "assets: stand-in assets for PushChair-v1" in r.stdout, r.stdout
    out = work / words[words.index("--out") + 1]  # relative to where the command ran
    rep = json.loads((out / "report.json").read_text())
    assert rep["argv"] == words[1:] and rep["server"] == DEFAULT_SERVER
    assert rep["model"]["name"] == "pushchair-rnrdp" and rep["env"]["name"] == "PushChair (stand-in assets)"
    steps = int(words[words.index("--max-steps") + 1])
    assert [ep["length"] for ep in rep["runs"][0]["episodes"]] == [steps]


@pytest.mark.parametrize("where", ["checkout", "elsewhere"])
def test_without_ms2_venv_one_line_names_the_setup_command(tmp_path, where):
    env = {**user_env(tmp_path / "cache"), MS2_VENV_VAR: str(tmp_path / "no-venv")}
    r = subprocess.run(shlex.split("rnrdp-client --env PushChair"), cwd=ROOT if where == "checkout" else tmp_path,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 3
    line = one_line_error(r)
    setup = "bash scripts/setup-ms2.sh" if where == "checkout" else f"bash {ROOT / 'scripts' / 'setup-ms2.sh'}"
    assert f"`{setup}`" in line and str(tmp_path / "no-venv" / "bin" / "rnrdp-client") in line, line
    assert not (tmp_path / "cache").exists()  # nothing written before the simulator is there


def test_a_rerun_that_lacks_mani_skill2_stops_instead_of_looping(tmp_path):
    env = {**user_env(tmp_path / "cache"), MS2_RERUN_VAR: "1"}
    r = subprocess.run(shlex.split("rnrdp-client --env TurnFaucet"), cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3
    line = one_line_error(r)
    assert "already re-run" in line and MS2_RERUN_VAR in line and "`bash scripts/setup-ms2.sh`" in line, line
    assert RERUN_NOTICE not in r.stderr


def test_called_in_process_the_rerun_is_a_child_and_its_exit_code_comes_back(monkeypatch, capfd):
    if not MS2_CLIENT.exists():
        pytest.skip(".venv-ms2 is absent: run scripts/setup-ms2.sh")
    from rnrdp_sim.cli import main

    monkeypatch.delenv(MS2_RERUN_VAR, raising=False)
    monkeypatch.delenv(MS2_VENV_VAR, raising=False)
    # .venv-ms2's client refuses this --server itself (exit 2), before any simulator is built
    rc = main(["--env", "PushChair", "--server", "ftp://127.0.0.1:1"])
    err = capfd.readouterr().err
    assert rc == 2, err
    assert err.count(RERUN_NOTICE) == 1 and "--server" in err.splitlines()[-1], err
