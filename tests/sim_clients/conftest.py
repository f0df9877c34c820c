"""Fixtures: random-weight checkpoints and a real ``rnrdp-serve`` on free loopback ports."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rnrdp_server.testing import ServerProcess, free_port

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


def start_server(ckpts: dict[str, Path], *, zenoh: bool = False, extra: list[str] | None = None,
                 wait_s: float = 90.0) -> ServerProcess:
    """A real rnrdp-serve with these checkpoints (``srv.http``, and ``srv.zenoh`` with ``zenoh``)."""
    args = []
    for name, path in ckpts.items():
        args += ["--ckpt", f"{name}={path}"]
    # fp32: these tests compare served episodes with in-process fp32 ones to float rounding;
    # the default --precision auto may run a Relocate-sized batch of 2 or more in bf16
    args += ["--http", "127.0.0.1:0", "--precision", "fp32"]
    zep = None
    if zenoh:
        zep = f"tcp/127.0.0.1:{free_port()}"
        args += ["--zenoh", "--zenoh-listen", zep]
    srv = ServerProcess(args + list(extra or []), ready_timeout=wait_s, env=sim_env()).start()
    srv.zenoh = f"zenoh:{zep}" if zep else None
    if zenoh:
        # listening is not the same as routed: wait until a fresh client sees the queryables
        from rnrdp_client import list_models

        t0 = time.monotonic()
        while True:
            try:
                if list_models(srv.zenoh, timeout_s=2.0):
                    break
            except Exception:  # noqa: BLE001
                pass
            if time.monotonic() - t0 > wait_s:
                srv.stop()
                raise RuntimeError(f"rnrdp-serve's Zenoh side not ready after {wait_s} s:\n{srv.log_tail()}")
            time.sleep(0.3)
    return srv


@pytest.fixture(scope="session")
def server(ckpt_dir, tmp_path_factory):
    """One server for most tests: every test checkpoint, HTTP and Zenoh."""
    srv = start_server({k: ckpt_dir / f"{k}.pt" for k in CKPTS}, zenoh=True)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def relocate():
    """The real Adroit Relocate env (MuJoCo), one per test module."""
    from rnrdp_sim.envs import make_env, resolve_env

    env = make_env(resolve_env("Relocate"))
    yield env
    env.close()


def run_cli(args: list[str], *, timeout: float = 120.0, env: dict | None = None) -> subprocess.CompletedProcess:
    """``rnrdp-client ARGS`` in a subprocess (keeps ManiSkill's torch out of the test process)."""
    return subprocess.run(
        [_exe("rnrdp-client"), *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout, env=env or sim_env()
    )
