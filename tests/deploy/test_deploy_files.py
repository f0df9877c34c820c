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
    for name in ("relocate-rnrdp.pt", "relocate-dp.pt"):  # the shipped checkpoints it names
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
