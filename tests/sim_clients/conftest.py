"""Fixtures: random-weight checkpoints and a real ``rnrdp-serve`` on free loopback ports."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rnrdp_server.testing import free_port

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
HERE = Path(__file__).parent

CKPTS = {
    "relocate": "Relocate:rnrdp",
    "relocate_dp": "Relocate:dp",
    "door": "Door:rnrdp",
    "stackcube": "StackCube:rnrdp",
    "pusht": "PushT:rnrdp:31:6",  # ManiSkill3 3.0.1 has a 6-dim PushT action
}



def _exe(name: str) -> str:
    p = VENV_BIN / name
    return str(p) if p.exists() else name


def sim_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@pytest.fixture(scope="session")
def ckpt_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ckpts")
    subprocess.run(
        [sys.executable, str(HERE / "make_ckpts.py"), str(out), *[f"{k}={v}" for k, v in CKPTS.items()]],
        check=True, capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    return out


class Server:
    def __init__(self, proc: subprocess.Popen, http: str, zenoh: str | None, log: Path):
        self.proc, self.http, self.zenoh, self.log = proc, http, zenoh, log

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


def start_server(ckpts: dict[str, Path], log_dir: Path, *, zenoh: bool = False, extra: list[str] | None = None,
                 wait_s: float = 90.0) -> Server:
    import httpx

    port = free_port()
    cmd = [_exe("rnrdp-serve")]
    for name, path in ckpts.items():
        cmd += ["--ckpt", f"{name}={path}"]
    cmd += ["--http", f"127.0.0.1:{port}"]
    zep = None
    if zenoh:
        zport = free_port()
        zep = f"tcp/127.0.0.1:{zport}"
        cmd += ["--zenoh", "--zenoh-listen", zep]
    cmd += list(extra or [])
    log = log_dir / f"server-{port}.log"
    fh = open(log, "w")
    proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=sim_env())
    srv = Server(proc, f"http://127.0.0.1:{port}", f"zenoh:{zep}" if zep else None, log)
    t0 = time.monotonic()
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"rnrdp-serve exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            if httpx.get(f"{srv.http}/models", timeout=1.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() - t0 > wait_s:
            srv.stop()
            raise RuntimeError(f"rnrdp-serve not ready after {wait_s} s:\n{log.read_text()[-3000:]}")
        time.sleep(0.2)
    if zenoh:
        # The HTTP side being up does not mean the Zenoh queryable is: ask it too.
        from rnrdp_client import list_models

        while True:
            try:
                if list_models(srv.zenoh):
                    break
            except Exception:  # noqa: BLE001
                pass
            if time.monotonic() - t0 > wait_s:
                srv.stop()
                raise RuntimeError(f"rnrdp-serve's Zenoh side not ready after {wait_s} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.3)
    return srv


@pytest.fixture(scope="session")
def server(ckpt_dir, tmp_path_factory):
    """One server for most tests: every test checkpoint, HTTP and Zenoh."""
    srv = start_server({k: ckpt_dir / f"{k}.pt" for k in CKPTS}, tmp_path_factory.mktemp("srvlog"), zenoh=True)
    yield srv
    srv.stop()


def run_cli(args: list[str], *, timeout: float = 120.0, env: dict | None = None) -> subprocess.CompletedProcess:
    """``rnrdp-client ARGS`` in a subprocess (keeps ManiSkill's torch out of the test process)."""
    return subprocess.run(
        [_exe("rnrdp-client"), *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout, env=env or sim_env()
    )
