"""``rnrdp-client --obs rgb|rgbd``: camera envs (real MuJoCo / SAPIEN frames), the obs
packing on the wire, the /models obs-spec check, and -- where the core library has visual
policies -- real camera frames streamed to a real server over HTTP and Zenoh and in process."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from rnrdp_sim.envs import resolve_env
from rnrdp_sim.visual import (
    ObsChoice, format_spec, obs_choice_from_spec, obs_spec_of_model, spec_mismatch, wire_cost,
)

from .conftest import run_cli, start_server

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")

SIZE = 32


def _visual_policies() -> bool:
    from rnrdp.config import PolicyConfig

    return "image_keys" in {f.name for f in dataclasses.fields(PolicyConfig)}


@pytest.fixture(scope="module")
def door_rgbd():
    from rnrdp_sim.visual import AdroitCameraEnv

    env = AdroitCameraEnv(resolve_env("Door"), ObsChoice("rgbd", "vil_camera", SIZE))
    yield env
    env.close()


def test_adroit_camera_env(door_rgbd):
    from rnrdp_sim.envs import make_env

    obs = door_rgbd.reset(3)
    assert set(obs) == {"state", "vil_camera_rgb", "vil_camera_depth"}
    assert obs["state"].shape == (27,) and obs["state"].dtype == np.float32
    assert obs["vil_camera_rgb"].shape == (SIZE, SIZE, 3) and obs["vil_camera_rgb"].dtype == np.uint8
    assert obs["vil_camera_depth"].shape == (SIZE, SIZE, 1) and obs["vil_camera_depth"].dtype == np.uint16
    plain = make_env(resolve_env("Door"))
    full = plain.reset(3)
    plain.close()
    np.testing.assert_array_equal(obs["state"], full[:27])  # the hand's joints, no door or handle pose
    assert door_rgbd.obs_dim == 27 and door_rgbd.obs_spec == {
        "state": ((27,), "float32"), "vil_camera_rgb": ((SIZE, SIZE, 3), "uint8"),
        "vil_camera_depth": ((SIZE, SIZE, 1), "uint16")}
    out = door_rgbd.step(np.zeros(door_rgbd.action_dim, np.float32))
    assert set(out.obs) == set(obs) and out.obs["vil_camera_rgb"].std() > 5


def test_two_adroit_cameras():
    from rnrdp_sim.visual import AdroitCameraEnv

    env = AdroitCameraEnv(resolve_env("Relocate"), ObsChoice("rgb", "vil_camera,fixed", 24))
    try:
        obs = env.reset(0)
    finally:
        env.close()
    assert set(obs) == {"state", "vil_camera_rgb", "fixed_rgb"} and obs["state"].shape == (30,)
    assert obs["fixed_rgb"].shape == (24, 24, 3) and not np.array_equal(obs["fixed_rgb"], obs["vil_camera_rgb"])


def test_maniskill_camera_env():
    pytest.importorskip("mani_skill")
    from rnrdp_sim.envs import EnvUnavailable
    from rnrdp_sim.visual import ManiSkill3CameraEnv

    try:
        env = ManiSkill3CameraEnv(resolve_env("PushT"), ObsChoice("rgb", "base_camera", SIZE))
    except EnvUnavailable as e:
        if "vulkan" in str(e).lower():
            pytest.skip(str(e))
        raise
    try:
        obs = env.reset(0)
        assert set(obs) == {"state", "base_camera_rgb"}
        assert obs["base_camera_rgb"].shape == (SIZE, SIZE, 3) and obs["base_camera_rgb"].dtype == np.uint8
        assert obs["state"].shape == (env.obs_dim,) == (21,)
        out = env.step(np.zeros(env.action_dim, np.float32))
        assert out.obs["base_camera_rgb"].std() > 5
    finally:
        env.close()


def test_obs_packing_keeps_frames_byte_exact(door_rgbd):
    """The client's payload on the existing wire: uint8 / uint16 ndarrays as msgpack bin,
    decoded to the same bytes; an act request is the frames plus a small envelope."""
    from rnrdp_client import wire
    from rnrdp_client.client import _obs_payload

    obs = door_rgbd.reset(5)
    payload = _obs_payload(obs)
    assert payload["vil_camera_rgb"].dtype == np.uint8 and payload["vil_camera_depth"].dtype == np.uint16
    data = wire.encode({"obs": payload, "model": "door"})
    back = wire.decode(data)["obs"]
    for k, v in obs.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape
        np.testing.assert_array_equal(back[k], v)
    images = SIZE * SIZE * 3 + SIZE * SIZE * 2
    cost = wire_cost(obs, "door", repeats=5)
    assert cost["request_bytes"] == len(data) and cost["image_bytes"] == images
    assert images < cost["request_bytes"] < images + 400
    assert cost["state_request_bytes"] < 400 and cost["image_codec_ms"] >= 0


def test_obs_spec_matching():
    model = obs_spec_of_model({"obs_spec": {"state": {"shape": [27], "dtype": "float32"},
                                            "vil_camera_rgb": {"shape": [84, 84, 3], "dtype": "uint8"}}})
    assert obs_choice_from_spec(model, "adroit").__repr__() == "--obs rgb --camera vil_camera --size 84"
    got = obs_spec_of_model({"obs_spec": {"state": {"shape": [27], "dtype": "float32"},
                                          "vil_camera_rgb": {"shape": [64, 64, 3], "dtype": "uint8"},
                                          "vil_camera_depth": {"shape": [64, 64, 1], "dtype": "uint16"}}})
    assert spec_mismatch(model, model) is None
    assert spec_mismatch(model, got) == ("vil_camera_rgb is (64, 64, 3) uint8 (model: (84, 84, 3) uint8); "
                                         "extra vil_camera_depth")
    assert spec_mismatch(model, {"state": ((27,), "float32")}) == "no vil_camera_rgb"
    two = obs_spec_of_model({"obs_spec": {"state": {"shape": [25], "dtype": "float32"},
                                          "base_camera_rgb": {"shape": [64, 64, 3], "dtype": "uint8"},
                                          "hand_camera_rgb": {"shape": [64, 64, 3], "dtype": "uint8"}}})
    assert repr(obs_choice_from_spec(two, "maniskill3")) == "--obs rgb --camera base_camera,hand_camera --size 64"
    # a server listing no obs_spec: the state vector alone
    assert obs_spec_of_model({"obs_dim": 39}) == {"state": ((39,), "float32")}
    assert format_spec({"state": ((3,), "float32")}) == "state (3,) float32"


@pytest.fixture(scope="module")
def state_server(ckpt_dir):
    srv = start_server({"door": ckpt_dir / "door.pt"})
    yield srv
    srv.stop()


def test_camera_frames_for_a_state_model_are_refused_in_one_line(state_server):
    r = run_cli(["--env", "Door", "--server", state_server.http, "--obs", "rgb", "--size", str(SIZE),
                 "--episodes", "1", "--max-steps", "2", "--no-plots", "--no-progress"])
    assert r.returncode == 4, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("rnrdp-client:")]
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert "takes state (39,) float32, but Door with --obs rgb gives state (27,) float32, vil_camera_rgb" in lines[0]
    assert "run with --obs state" in lines[0]


def test_camera_options_need_obs():
    r = run_cli(["--env", "Door", "--camera", "fixed"])
    assert r.returncode == 2 and "--camera and --size go with --obs rgb|rgbd" in r.stderr


# ---------------------------------------------------------------------------- visual models


@pytest.fixture(scope="module")
def visual_ckpt(tmp_path_factory):
    if not _visual_policies():
        pytest.skip("the core library has no visual policies yet (PolicyConfig.image_keys, issue 15 part A)")
    from rnrdp_server.testing import make_checkpoint

    d = tmp_path_factory.mktemp("visckpt")
    return make_checkpoint(
        d / "door-rgb.pt", "rnrdp", obs_dim=27, action_dim=28, task="Door", seed=1, env_id="AdroitHandDoor-v1",
        max_episode_steps=300, image_keys=["vil_camera_rgb"], image_shapes=[[SIZE, SIZE, 3]],
        image_crop=(28, 28), image_feature_dim=16,
    )


@pytest.fixture(scope="module")
def visual_server(visual_ckpt):
    srv = start_server({"door-rgb": visual_ckpt}, zenoh=True)
    yield srv
    srv.stop()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_camera_frames_streamed_to_a_visual_model(visual_server, transport, tmp_path):
    server = visual_server.http if transport == "http" else visual_server.zenoh
    out = tmp_path / "run"
    # no --size: the client takes the model's (from /models' obs_spec)
    r = run_cli(["--env", "Door", "--server", server, "--obs", "rgb", "--episodes", "2", "--sessions", "2",
                 "--max-steps", "4", "--out", str(out), "--no-plots", "--no-progress"], timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["env"]["obs_spec"]["vil_camera_rgb"] == [[SIZE, SIZE, 3], "uint8"]
    assert rep["runs"][0]["summary"]["episodes"] == 2
    assert all(len(e["steps"]) == 4 if "steps" in e else True for e in rep["runs"][0]["episodes"])
    w = rep["wire"]
    assert w["image_bytes"] == SIZE * SIZE * 3 and w["request_bytes"] > w["image_bytes"]
    assert 0 <= w["image_codec_share_of_rtt_p50"] < 1
    assert "B of images" in r.stdout and "of the" in r.stdout


def test_size_mismatch_with_a_visual_model_is_one_line(visual_server):
    r = run_cli(["--env", "Door", "--server", visual_server.http, "--obs", "rgb", "--size", "48",
                 "--camera", "vil_camera", "--episodes", "1", "--no-plots", "--no-progress"])
    assert r.returncode == 4
    (line,) = [ln for ln in r.stderr.splitlines() if ln.startswith("rnrdp-client:")]
    assert f"vil_camera_rgb is (48, 48, 3) uint8 (model: ({SIZE}, {SIZE}, 3) uint8)" in line
    assert f"run with --obs rgb --camera vil_camera --size {SIZE}" in line


def test_visual_checkpoint_in_process(visual_ckpt):
    r = run_cli(["--ckpt", str(visual_ckpt), "--episodes", "2", "--max-steps", "3", "--no-progress", "--json"],
                timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["episodes"] == 2 and res["env_id"] == "AdroitHandDoor-v1"
    r = run_cli(["--ckpt", str(visual_ckpt), "--obs", "rgbd", "--episodes", "1", "--no-progress"])
    assert r.returncode == 2 and "extra vil_camera_depth" in r.stderr and "Traceback" not in r.stderr
