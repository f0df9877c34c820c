"""openpi clients served: the real ``openpi-client`` package (in ``.venv-openpi``, made by
``scripts/setup-openpi.sh``) against a real ``rnrdp-serve --openpi-ws``, compared with the
HTTP path of the same server; plus the codec, key rule and flags in process."""

from __future__ import annotations

import json
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest

from rnrdp_client import PolicyClient, wire
from rnrdp_server.cli import argv_of, build_parser, server_config
from rnrdp_server.config import OpenpiConfig, SpecError
from rnrdp_server.errors import ApiError
from rnrdp_server.openpi_ws import default_map, load_obs_map, map_obs, packb, unpackb
from rnrdp_server.testing import ServerProcess

from .conftest import ACT_DIM, OBS_DIM, SERVER_THREADS

ROOT = Path(__file__).resolve().parents[2]
OPENPI_PY = ROOT / ".venv-openpi" / "bin" / "python"
KEY = "robot-5c1e0a9d77"
RNRDP, DP = "tiny-rnrdp", "tinydp-dp-ddim8"
T_A = 8  # make_checkpoint's DP action horizon

# Runs in .venv-openpi, which has openpi-client and not this project: one JSON request a line
# on stdin, one JSON answer a line on stdout.
DRIVER = r'''
import json, sys
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

conns = {}
for line in sys.stdin:
    req = json.loads(line)
    op, cid = req["op"], req.get("id")
    try:
        if op == "connect":
            conns[cid] = c = WebsocketClientPolicy(req["uri"], api_key=req.get("api_key"))
            out = {"metadata": c.get_server_metadata()}
        elif op == "infer":
            obs = {k: np.asarray(v["data"], dtype=v["dtype"]) for k, v in req["obs"].items()}
            r = conns[cid].infer(obs)
            a = r["actions"]
            out = {"actions": a.tolist(), "dtype": str(a.dtype), "step": r["step"], "timing": r["server_timing"]}
        elif op == "close":
            conns.pop(cid)._ws.close()
            out = {}
    except Exception as e:
        out = {"error": f"{type(e).__name__}: {e}"}
    print(json.dumps(out, default=str), flush=True)
'''


class Driver:
    def __init__(self, python: Path, script: Path):
        self.proc = subprocess.Popen([str(python), str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def __call__(self, op: str, **kw) -> dict:
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, f"the openpi driver exited with {self.proc.poll()}"
        return json.loads(line)

    def infer(self, cid: str, obs, key: str = "state") -> dict:
        a = np.asarray(obs)
        return self("infer", id=cid, obs={key: {"dtype": str(a.dtype), "data": a.tolist()}})


@pytest.fixture(scope="module")
def openpi_server(ckpts, tmp_path_factory):
    if not OPENPI_PY.exists():
        pytest.skip(f"{OPENPI_PY} is missing: run scripts/setup-openpi.sh (openpi-client 0.1.2 in a throwaway venv)")
    d = tmp_path_factory.mktemp("openpi")
    keys = d / "keys"
    keys.write_text(f"robot:{KEY}\n")
    keys.chmod(0o600)
    srv = ServerProcess(
        ["--ckpt", ckpts["rnrdp"], "--ckpt", ckpts["dp"], "--http", "127.0.0.1:0", "--openpi-ws", "127.0.0.1:0",
         "--api-keys", str(keys), "--precision", "fp32", *SERVER_THREADS]
    ).start()
    srv.openpi = next(t[len("openpi="):] for t in srv.ready_line.split() if t.startswith("openpi="))
    (d / "driver.py").write_text(DRIVER)
    drv = Driver(OPENPI_PY, d / "driver.py")
    yield srv, drv
    drv.proc.stdin.close()
    drv.proc.wait(10)
    rc = srv.stop()
    assert rc == 0, srv.log_tail()


def http_actions(srv, model: str, seed: int, obs_seq) -> np.ndarray:
    pc = PolicyClient(srv.http, model=model, seed=seed, api_key=KEY)
    try:
        return np.stack([pc.act(o) for o in obs_seq])
    finally:
        pc.close()


def session_status(srv, sid: str) -> int:
    req = urllib.request.Request(f"{srv.http}/session/{sid}", headers={"Authorization": f"Bearer {KEY}"})
    try:
        return urllib.request.urlopen(req, timeout=10).status
    except urllib.error.HTTPError as e:
        return e.code


def observations(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-2, 2, (n, OBS_DIM)).astype(np.float32)


@pytest.mark.integration
def test_metadata_first_and_one_session_per_connection(openpi_server):
    srv, drv = openpi_server
    md = drv("connect", id="m", uri=f"{srv.openpi}/{RNRDP}", api_key=KEY)["metadata"]
    assert (md["name"], md["kind"], md["obs_keys"], md["action_dim"], md["buffer_size"]) == (RNRDP, "rnrdp", ["state"], ACT_DIM, 8)
    assert md["execution"] == "relay" and md["obs_key_map"]["observation/state"] == "state"
    dmd = drv("connect", id="d", uri=f"{srv.openpi}?model={DP}&seed=4", api_key=KEY)["metadata"]
    assert (dmd["kind"], dmd["action_horizon"], dmd["seed"]) == ("dp", T_A, 4)
    assert session_status(srv, md["session_id"]) == 200  # the connection's session, made on connect
    for cid in ("m", "d"):
        drv("close", id=cid)
    # each connection's session is deleted on disconnect, each on its own server thread: wait for both
    deadline = time.monotonic() + 10
    for sid in (md["session_id"], dmd["session_id"]):
        while session_status(srv, sid) == 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert session_status(srv, sid) == 404
    no_model = drv("connect", id="x", uri=srv.openpi, api_key=KEY)["error"]
    assert "1008" in no_model and RNRDP in no_model and DP in no_model  # two served: the reason lists them


@pytest.mark.integration
def test_rnrdp_infer_is_the_http_act_one_action_a_call(openpi_server):
    srv, drv = openpi_server
    obs = observations(12, seed=1)
    want = http_actions(srv, RNRDP, 11, obs)
    drv("connect", id="r", uri=f"{srv.openpi}/{RNRDP}?seed=11", api_key=KEY)
    for t, o in enumerate(obs):
        r = drv.infer("r", o, key=("state", "observation/state", "observation.state")[t % 3])
        assert r["dtype"] == "float32" and r["step"] == t and r["timing"]["infer_ms"] > 0
        np.testing.assert_array_equal(np.asarray(r["actions"], np.float32), want[t][None])
    drv("close", id="r")


@pytest.mark.integration
def test_dp_infer_returns_the_chunk_and_the_next_infer_replans(openpi_server):
    """Each infer returns a whole chunk (T_a actions), which the client executes: the chunk
    equals the HTTP acts' T_a actions planned on the same observation, and the next infer
    plans on its own observation, as HTTP act T_a does (its window holds the last observation
    the server saw, so the HTTP session repeats each one for the T_a steps it covers)."""
    srv, drv = openpi_server
    obs = observations(2 * T_A, seed=2)
    want = http_actions(srv, DP, 5, [obs[0]] * T_A + [obs[T_A]] * T_A)
    drv("connect", id="p", uri=f"{srv.openpi}/{DP}?seed=5", api_key=KEY)
    for t in (0, T_A):
        r = drv.infer("p", obs[t].astype(np.float64))  # float64 in, as numpy robots send
        got = np.asarray(r["actions"], np.float32)
        assert got.shape == (T_A, ACT_DIM) and r["step"] == t
        np.testing.assert_array_equal(got, want[t : t + T_A])
    drv("close", id="p")


@pytest.mark.integration
def test_bad_observations_are_refused_and_change_nothing(openpi_server):
    srv, drv = openpi_server
    obs = observations(3, seed=3)
    want = http_actions(srv, RNRDP, 9, obs)
    drv("connect", id="b", uri=f"{srv.openpi}/{RNRDP}?seed=9", api_key=KEY)
    assert drv.infer("b", obs[0])["step"] == 0
    nan = obs[1].copy()
    nan[2] = np.nan
    bad = [
        (drv.infer("b", obs[1][:4]), "(4,)"),
        (drv.infer("b", nan), "NaN"),
        (drv.infer("b", obs[1], key="bogus"), "'bogus'"),
        (drv.infer("b", np.asarray(list("abcde"))), "'<U1'"),  # openpi's client packs text arrays; no model takes them
        (drv("infer", id="b", obs={"state": {"dtype": "float32", "data": obs[1].tolist()},
                                   "observation/state": {"dtype": "float32", "data": obs[1].tolist()}}), "both give"),
    ]
    for reply, named in bad:
        assert reply["error"].startswith("RuntimeError: Error in inference server") and named in reply["error"], reply
    for t in (1, 2):  # same connection, same session: it acts as if the refusals never came
        r = drv.infer("b", obs[t])
        assert r["step"] == t
        np.testing.assert_array_equal(np.asarray(r["actions"], np.float32), want[t][None])
    drv("close", id="b")


@pytest.mark.integration
def test_api_key_rides_on_the_header(openpi_server):
    srv, drv = openpi_server
    wrong = drv("connect", id="w", uri=f"{srv.openpi}/{RNRDP}", api_key="not-a-key")["error"]
    assert "1008" in wrong and "not one this server knows" in wrong and "not-a-key" not in wrong
    none = drv("connect", id="n", uri=f"{srv.openpi}/{RNRDP}")["error"]
    assert "1008" in none and "needs an API key" in none


@pytest.mark.integration
def test_two_connections_are_two_independent_sessions(openpi_server):
    srv, drv = openpi_server
    obs = observations(6, seed=4)
    want = {s: http_actions(srv, RNRDP, s, obs) for s in (1, 2)}
    sids = {drv("connect", id=f"c{s}", uri=f"{srv.openpi}/{RNRDP}?seed={s}", api_key=KEY)["metadata"]["session_id"]
            for s in (1, 2)}
    assert len(sids) == 2
    for t, o in enumerate(obs):  # interleaved
        for s in (1, 2):
            np.testing.assert_array_equal(np.asarray(drv.infer(f"c{s}", o)["actions"], np.float32), want[s][t][None])
    counted = [drv("connect", id=f"k{i}", uri=f"{srv.openpi}/{RNRDP}", api_key=KEY)["metadata"]["seed"] for i in range(2)]
    assert counted[0] != counted[1]  # without ?seed=, each connection its own seed from the counter
    for cid in ("c1", "c2", "k0", "k1"):
        drv("close", id=cid)


# -- in process ----------------------------------------------------------------------------
def _nd(dtype: str, shape, data: bytes) -> bytes:
    return msgpack.packb({"state": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}}, use_bin_type=True)


@pytest.mark.unit
def test_codec_decodes_openpi_arrays_and_refuses_unsafe_ones():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    back = unpackb(packb({"state": a, "n": np.int64(3)}))
    np.testing.assert_array_equal(back["state"], a)
    assert back["n"] == 3
    for msg, named in [
        (_nd("|O", [1], b"\0" * 8), "'|O'"),  # object pointers from the wire: never
        (_nd(">f4", [2], b"\0" * 8), "'>f4'"),
        (_nd("<f4", [3], b"\0" * 8), "8 bytes"),
        (_nd("<f4", [-2], b""), "[-2]"),
        (msgpack.packb(msgpack.ExtType(1, b"x")), "ext type 1"),
    ]:
        with pytest.raises(wire.WireError, match=named.replace("[", r"\[").replace("|", r"\|")):
            unpackb(msg)


@pytest.mark.unit
def test_key_rule_and_obs_map_file(tmp_path):
    table = default_map(["state", "front_rgb"])
    x, img = np.zeros(5), np.zeros((2, 2, 3), np.uint8)
    got = map_obs({"observation": {"state": x}, "observation.front_rgb": img}, table, ["state", "front_rgb"])
    assert set(got) == {"state", "front_rgb"} and got["front_rgb"] is img
    with pytest.raises(ApiError, match="no 'front_rgb'.*'observation/front_rgb'"):
        map_obs({"state": x}, table, ["state", "front_rgb"])
    f = tmp_path / "map.json"
    f.write_text(json.dumps({"joints": "state", "prompt": None}))
    fixed = load_obs_map(str(f), {"state"})
    assert set(map_obs({"joints": x, "prompt": np.zeros(1)}, fixed, ["state"])) == {"state"}
    f.write_text(json.dumps({"joints": "qpos"}))
    with pytest.raises(SpecError, match=r"'joints' maps to 'qpos'"):
        load_obs_map(str(f), {"state"})


@pytest.mark.unit
def test_openpi_flags_round_trip_and_bad_values_are_named():
    args = build_parser().parse_args(["--ckpt", "a.pt", "--openpi-ws", "0.0.0.0:8765", "--openpi-model", "m",
                                      "--openpi-obs-map", "map.json", "--no-http"])
    cfg = server_config(args, device="cpu")
    assert cfg.openpi == OpenpiConfig("0.0.0.0:8765", "m", "map.json") and cfg.openpi.enabled
    assert server_config(build_parser().parse_args(argv_of(cfg)), device="cpu").openpi == cfg.openpi
    with pytest.raises(SpecError, match="--openpi-ws expects HOST:PORT, got 'nowhere'"):
        OpenpiConfig("nowhere")
