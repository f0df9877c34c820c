"""The deploy/ files against the real CLI and a real Zenoh router."""

from __future__ import annotations

import re
import shlex
import socket
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient
from rnrdp_server.cli import build_parser
from rnrdp_server.config import parse_ckpt_spec
from rnrdp_server.replica import check_replica_id
from rnrdp_server.testing import ServerProcess, ZenohRouter, make_checkpoint

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _env_file(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            k, v = line.split("=", 1)
            out[k] = v
    return out


def _exec_start(env: dict[str, str]) -> list[str]:
    """The unit's ExecStart as systemd expands it: ``$VAR`` splits into words, ``${VAR}`` is one."""
    line = next(x for x in (DEPLOY / "rnrdp-serve.service").read_text().splitlines() if x.startswith("ExecStart="))
    words = []
    for w in shlex.split(line[len("ExecStart="):]):
        m = re.fullmatch(r"\$(\w+)", w)
        if m:
            words += env[m.group(1)].split()
        else:
            words.append(re.sub(r"\$\{(\w+)\}", lambda g: env[g.group(1)], w))
    return words


def test_unit_command_line_parses_with_the_real_cli():
    env = _env_file(DEPLOY / "rnrdp-serve.env")
    argv = _exec_start(env)
    assert argv[0].endswith("/rnrdp-serve")
    args = build_parser().parse_args(argv[1:])
    assert len(args.ckpt) == 2 and args.zenoh and args.zenoh_mode == "client"
    specs = [parse_ckpt_spec(c) for c in args.ckpt]
    assert specs[1].name == "relocate-dp-ddim8" and specs[1].sampler.suffix == "ddim8"
    assert args.http == "127.0.0.1:8000" and args.max_sessions == 10000
    assert args.precision == "auto" and args.max_batch == 32
    assert Path(args.zenoh_config).name == "zenoh-client.json5"
    # systemd's %l is the short host name: a fixed replica id per machine, valid as one
    assert args.replica_id == "%l" and check_replica_id(socket.gethostname().split(".")[0])
    for name in ("relocate-rnrdp", "relocate-dp"):  # the shipped checkpoints it names
        assert (DEPLOY.parent / "checkpoints" / name).exists()


def test_env_file_turns_on_api_keys_and_reload_rereads_them(monkeypatch):
    """systemd exports the env file's RNRDP_API_KEYS_FILE to the server, which reads it
    itself; ExecReload sends the SIGHUP that re-reads the file."""
    env = _env_file(DEPLOY / "rnrdp-serve.env")
    assert env["RNRDP_API_KEYS_FILE"] == "/etc/rnrdp/api-keys"
    monkeypatch.setenv("RNRDP_API_KEYS_FILE", env["RNRDP_API_KEYS_FILE"])
    args = build_parser().parse_args(_exec_start(env)[1:])
    assert args.api_keys == "/etc/rnrdp/api-keys"
    unit = (DEPLOY / "rnrdp-serve.service").read_text()
    assert "ExecReload=/bin/kill -HUP $MAINPID" in unit


def test_zenoh_file_serves_through_a_router(tmp_path):
    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh-client.json5"))
    assert conf.get_json("mode") == '"client"'
    with ZenohRouter() as router:
        ckpt = make_checkpoint(tmp_path / "t.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=4)
        ep = router.endpoint
        srv = ServerProcess(
            ["--ckpt", ckpt, "--no-http", "--zenoh", "--zenoh-config", str(DEPLOY / "zenoh-client.json5"),
             "--zenoh-mode", "client", "--zenoh-connect", ep, "--torch-threads", "1"]
        ).start()
        try:
            with PolicyClient(f"zenoh:{ep}", zenoh_mode="client", zenoh_config=str(DEPLOY / "zenoh-client.json5"), seed=1) as pc:
                a = pc.act(np.zeros(5, np.float32))
                assert a.shape == (3,) and pc.last_timing["nfe"] == 4
        finally:
            assert srv.stop() == 0, srv.log_tail()


# -- restarts: the stop fits the drain, the state dir survives the sandbox -----------------
SYSTEMD_VARS = {"MAINPID"}  # set by systemd itself, not by the environment file


def _unit() -> dict[str, dict[str, list[str]]]:
    """The unit file as ``{section: {key: [values, in order]}}`` (comments dropped)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for line in (DEPLOY / "rnrdp-serve.service").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
            continue
        k, v = line.split("=", 1)
        section.setdefault(k.strip(), []).append(v.strip())
    return out


def _seconds(value: str) -> float:
    """A systemd time span such as ``60``, ``90s``, ``2min`` or ``1min 30s``, in seconds."""
    units = {"": 1, "s": 1, "sec": 1, "m": 60, "min": 60, "h": 3600}
    total = 0.0
    for num, unit in re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", value):
        assert unit in units, f"time span {value!r}: unit {unit!r} not handled here"
        total += float(num) * units[unit]
    return total


def _under(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip("/") + "/")


def test_stop_timeout_outlasts_the_drain():
    svc = _unit()["Service"]
    env = _env_file(DEPLOY / "rnrdp-serve.env")
    args = build_parser().parse_args(_exec_start(env)[1:])
    drain = float(env["RNRDP_DRAIN_TIMEOUT_S"])
    assert args.drain_timeout_s == drain > 0
    (stop,) = svc["TimeoutStopSec"]
    # the acts in flight, then hand-offs or writes and the "moved" answers: a SIGKILL
    # before the drain ends would lose the sessions not yet written
    assert _seconds(stop) > drain + 5, (stop, drain)
    assert svc.get("KillSignal", ["SIGTERM"]) == ["SIGTERM"]  # the signal that drains
    assert svc["KillMode"] == ["mixed"]  # SIGTERM to the server alone; SIGKILL to all only after the timeout
    assert "ExecStop" not in svc  # the stop is KillSignal itself: a command here would race the drain


def test_exec_start_keeps_sessions_in_a_state_dir_the_sandbox_lets_it_write():
    svc = _unit()["Service"]
    env = _env_file(DEPLOY / "rnrdp-serve.env")
    args = build_parser().parse_args(_exec_start(env)[1:])
    state = args.state_dir
    assert state and state.startswith("/"), state
    assert svc["ProtectSystem"] == ["strict"]  # all of the file system read-only, but for what is named below
    writable = [f"/var/lib/{d}" for v in svc.get("StateDirectory", []) for d in v.split()]
    writable += [p.lstrip("-") for v in svc.get("ReadWritePaths", []) for p in v.split()]
    assert any(_under(state, w) for w in writable), (state, writable)
    readonly = [p.lstrip("-") for k in ("ReadOnlyPaths", "InaccessiblePaths") for v in svc.get(k, []) for p in v.split()]
    assert not any(_under(state, r) for r in readonly), (state, readonly)
    # PrivateTmp gives every start a fresh /tmp: state written there would never be restored
    assert not any(_under(state, t) for t in ("/tmp", "/var/tmp")), state


def test_every_variable_the_unit_uses_is_in_the_environment_file():
    env = _env_file(DEPLOY / "rnrdp-serve.env")
    used = set(re.findall(r"\$\{?(\w+)\}?", "\n".join(
        ln for ln in (DEPLOY / "rnrdp-serve.service").read_text().splitlines() if not ln.lstrip().startswith("#"))))
    assert used - SYSTEMD_VARS, "the unit uses no variable: the parse above is wrong"
    assert sorted(used - SYSTEMD_VARS - set(env)) == []
    # what the server reads from its environment itself: the replica key of the hand-offs
    from rnrdp_server.replica import REPLICA_KEY_ENV

    assert REPLICA_KEY_ENV in env


def test_a_drain_under_the_units_settings_fits_its_stop_timeout(tmp_path):
    """A real server with the unit's drain timeout and a state dir, 8 sessions, SIGTERM:
    it exits 0 with every session written, well within TimeoutStopSec."""
    import signal
    import time

    env = _env_file(DEPLOY / "rnrdp-serve.env")
    stop_s = _seconds(_unit()["Service"]["TimeoutStopSec"][0])
    ckpt = make_checkpoint(tmp_path / "t.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=4)
    state = tmp_path / "sessions"
    srv = ServerProcess(["--ckpt", ckpt, "--http", "127.0.0.1:0", "--state-dir", str(state),
                         "--drain-timeout-s", env["RNRDP_DRAIN_TIMEOUT_S"], "--torch-threads", "1"]).start()
    clients = []
    try:
        clients = [PolicyClient(srv.http, seed=i) for i in range(8)]
        for pc in clients:
            pc.act(np.zeros(5, np.float32))
        t0 = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        rc = srv.proc.wait(stop_s)
        took = time.monotonic() - t0
    finally:
        srv.kill()
        for pc in clients:
            pc.close()
    assert rc == 0, srv.log_tail()
    assert took < stop_s / 4, took
    assert "0 session(s) handed off, 8 saved, 0 lost" in srv.log_tail(), srv.log_tail()
    assert len(list(state.glob("*.state"))) == 8
