"""``ServerConfig``: every section refuses a bad value by naming it, strings are parsed,
and ``rnrdp-serve``'s flags and the config map onto each other both ways."""

from __future__ import annotations

import dataclasses
import json
import urllib.request

import pytest

from rnrdp_server.cli import argv_of, build_parser, main, server_config
from rnrdp_server.config import (
    CkptSpec,
    HttpConfig,
    ModelsConfig,
    ServeConfig,
    ServerConfig,
    SpecError,
    ZenohConfig,
    parse_sampler,
)
from rnrdp_server.testing import ServerProcess

from .conftest import SERVER_THREADS


def _models() -> ModelsConfig:
    return ModelsConfig(["x.pt"])


@pytest.mark.parametrize(
    "build, named",
    [
        (lambda: HttpConfig("nonsense"), "--http expects HOST:PORT, got 'nonsense'"),
        (lambda: HttpConfig("127.0.0.1:70000"), "'127.0.0.1:70000'"),
        (lambda: HttpConfig(keep_alive_s=0), "http.keep_alive_s=0"),
        (lambda: ZenohConfig(mode="tcp"), "--zenoh-mode expects peer, client or router, got 'tcp'"),
        (lambda: ZenohConfig(listen=["127.0.0.1:7447"]), "--zenoh-listen expects PROTOCOL/ADDRESS"),
        (lambda: ZenohConfig(prefix="lab/*"), "got 'lab/*'"),
        (lambda: ZenohConfig(prefix="/"), "got '/'"),
        (lambda: ModelsConfig([]), "models.ckpts is empty"),
        (lambda: ModelsConfig(["x.pt"], init="zeros"), "--init expects one of ladder, ladder-matched, noise, got 'zeros'"),
        (lambda: ModelsConfig(["x.pt"], dp_samplers="euler"), "unknown sampler 'euler'"),
        (lambda: ModelsConfig(["x.pt"], dp_samplers=()), "--dp-samplers expects"),
        (lambda: ModelsConfig(["x.pt"], dp_action_horizons=(0, 8)), "got (0, 8)"),
        (lambda: ModelsConfig(["bad name=x.pt"]), "model name 'bad name'"),
        (lambda: ServerConfig(_models(), device="gpu"), "--device expects auto, cpu, cuda or cuda:N, got 'gpu'"),
        (lambda: ServerConfig(_models(), precision="fp16"), "--precision expects auto, fp32 or bf16, got 'fp16'"),
        (lambda: ServerConfig(_models(), torch_threads=0), "--torch-threads expects an int >= 1, got 0"),
        (lambda: ServerConfig(_models(), switch_interval_ms=-1.0), "got -1.0"),
        (lambda: ServerConfig(_models(), api_keys=" "), "--api-keys expects a file, got ' '"),
        (lambda: ServerConfig(_models(), http=HttpConfig(None)), "nothing to serve on: --no-http without --zenoh"),
        (lambda: ServerConfig(_models(), engine={"max_batch": 4}), "engine must be a ServeConfig, got dict"),
        (lambda: ServerConfig(_models(), engine=ServeConfig(max_batch=0)), "max_batch=0"),
        (lambda: ServeConfig(drain_timeout_s=0), "drain_timeout_s=0 (> 0)"),
        (lambda: ServeConfig(state_dir=" "), "state_dir=' '"),
    ],
)
def test_a_bad_value_is_named_in_the_error(build, named):
    with pytest.raises(ValueError) as ei:
        build()
    assert named in str(ei.value)


def test_every_problem_is_said_at_once_and_the_config_is_frozen():
    with pytest.raises(SpecError) as ei:
        ServerConfig(_models(), device="tpu", precision="fp8", torch_threads=-2)
    msg = str(ei.value)
    assert "'tpu'" in msg and "'fp8'" in msg and "-2" in msg and msg.count(";") == 2
    cfg = ServerConfig(_models())
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.device = "cpu"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.http.bind = "0.0.0.0:80"  # type: ignore[misc]


def test_strings_are_parsed_and_scouting_follows_the_endpoints():
    m = ModelsConfig("fast=dp.pt:ddim4", dp_samplers="ddpm, ddim8", dp_action_horizons="1,8")
    assert m.ckpts == (CkptSpec("dp.pt", "fast", parse_sampler("ddim4")),)
    assert [s.suffix for s in m.dp_samplers] == ["ddpm", "ddim8"] and m.dp_action_horizons == (1, 8)
    assert ModelsConfig(["a.pt"]).dp_samplers == (parse_sampler("ddim8"),)  # DP is served with DDIM-8 by default
    assert ZenohConfig().multicast_scouting is True
    assert ZenohConfig(listen=["tcp/127.0.0.1:1"]).multicast_scouting is False
    assert ZenohConfig(listen="tcp/127.0.0.1:1").listen == ("tcp/127.0.0.1:1",)
    assert ZenohConfig(connect=["tcp/h:1"], multicast=True).multicast_scouting is True
    assert HttpConfig("[::1]:0").host_port == ("::1", 0) and HttpConfig(":8000").host_port == ("127.0.0.1", 8000)


def test_the_default_flags_make_the_default_config(monkeypatch):
    monkeypatch.delenv("RNRDP_API_KEYS_FILE", raising=False)
    cfg = server_config(build_parser().parse_args(["--ckpt", "x.pt", "--cpu-shards", "1", "--replica-id", "r1"]))
    assert cfg == ServerConfig(_models(), engine=ServeConfig(shards=1, replica_id="r1"))


def test_flags_and_config_map_onto_each_other(monkeypatch):
    monkeypatch.delenv("RNRDP_API_KEYS_FILE", raising=False)
    cfg = ServerConfig(
        models=ModelsConfig(["a.pt", "fast=dp.pt:ddim4", "/weird:path/x.pt"], dp_samplers="ddpm,ddim8",
                            dp_action_horizons=(1, 8), init="noise", compile=False, expected_latency_ms=100.0,
                            dp_latency_steps=None, expected_sessions=4, delay_slack_steps=2),
        engine=ServeConfig(max_batch=7, max_wait_ms=0.5, max_wait_frac=0.0, max_sessions=9, max_sessions_per_key=3,
                           session_ttl_s=12.5, max_body_bytes=4096, body_timeout_s=3.0, forward_delay_ms=1.5,
                           fast_path=False, shards=3, min_shard=2, inline=False, replica_id="rep-1",
                           state_dir="/var/lib/rnrdp/s", drain_timeout_s=7.5),
        http=HttpConfig("127.0.0.1:0", access_log=True),
        zenoh=ZenohConfig(enabled=True, mode="client", connect=("tcp/127.0.0.1:7447",), listen=("tcp/127.0.0.1:7448",),
                          multicast=False, config_file="z.json5", prefix="lab/rnrdp"),
        device="cpu", precision="bf16", api_keys="/etc/keys", torch_threads=2, switch_interval_ms=0.5,
    )
    assert server_config(build_parser().parse_args(argv_of(cfg))) == cfg
    off = dataclasses.replace(cfg, http=HttpConfig(None), zenoh=dataclasses.replace(cfg.zenoh, multicast=True))
    assert "--no-http" in argv_of(off) and server_config(build_parser().parse_args(argv_of(off))) == off
    with pytest.raises(ValueError, match="max_tombstones=5"):
        argv_of(dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_tombstones=5)))


def test_a_bad_flag_value_is_one_line_exit_2(capsys):
    assert main(["--ckpt", "x.pt", "--zenoh", "--zenoh-prefix", "a/*", "--http", "127.0.0.1:0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-serve: error: --zenoh-prefix") and "'a/*'" in err and "\n" not in err, err
    assert main(["--ckpt", "x.pt", "--zenoh", "--zenoh-connect", "localhost", "--no-http"]) == 2
    assert "--zenoh-connect expects PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447), got 'localhost'" in capsys.readouterr().err


def test_a_server_started_from_a_config(ckpts):
    cfg = ServerConfig(
        ModelsConfig([ckpts["rnrdp"], f"quick={ckpts['dp']}:ddim2"]),
        engine=ServeConfig(max_batch=4, replica_id="from-config"),
        http=HttpConfig("127.0.0.1:0"),
        device="cpu", precision="fp32", torch_threads=int(SERVER_THREADS[1]),
    )
    with ServerProcess.from_config(cfg) as srv:
        assert srv.replica == "from-config"
        models = json.loads(urllib.request.urlopen(f"{srv.http}/models", timeout=10).read())["models"]
    assert [m["name"] for m in models] == ["tiny-rnrdp", "quick"]
    assert models[1]["num_inference_steps"] == 2 and models[0]["precision"] == "fp32"
