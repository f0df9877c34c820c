"""Visual models on a real ``rnrdp-serve``: camera frames over HTTP and Zenoh, /models'
obs spec, every bad-image case refused by name with the session untouched, and image
sessions batched together acting exactly as alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rnrdp_client import PolicyClient, list_models, wire
from rnrdp_client.errors import BadRequest
from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint

from .conftest import SERVER_THREADS, run_concurrent_sessions

OBS_DIM, ACT_DIM = 5, 3
CAMS = {"front_rgb": ((32, 32, 3), np.uint8), "wrist_depth": ((32, 32, 1), np.uint16)}
VISUAL = dict(
    image_keys=list(CAMS),
    image_shapes=[list(s) for s, _ in CAMS.values()],
    image_crop=(28, 28),
    image_feature_dim=16,
)
TOL = dict(rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def vis_ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("vis")
    return {
        "rnrdp": make_checkpoint(d / "cam.pt", "rnrdp", obs_dim=OBS_DIM, action_dim=ACT_DIM, task="cam", seed=3, **VISUAL),
        "dp": make_checkpoint(d / "camdp.pt", "dp", obs_dim=OBS_DIM, action_dim=ACT_DIM, task="camdp", seed=4, **VISUAL),
    }


@pytest.fixture(scope="module")
def vserver(vis_ckpts):
    """'cam-rgbd-rnrdp' and 'camdp-rgbd-dp-ddim8' (default names: task, obs mode, kind) over HTTP and Zenoh."""
    zport = free_port()
    srv = ServerProcess(
        ["--ckpt", vis_ckpts["rnrdp"], "--ckpt", vis_ckpts["dp"], "--dp-samplers", "ddim8",
         "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         *SERVER_THREADS]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    yield srv
    rc = srv.stop()
    assert rc == 0, srv.log_tail()


@pytest.fixture(scope="module")
def vpolicies(vis_ckpts):
    from rnrdp.checkpoint import load_policy

    return {
        "cam-rgbd-rnrdp": load_policy(vis_ckpts["rnrdp"]),
        "camdp-rgbd-dp-ddim8": load_policy(vis_ckpts["dp"], sampler="ddim", num_inference_steps=8),
    }


def frames(n: int, seed: int) -> list[dict]:
    """``n`` observations: a state vector and one random frame per camera, as a robot sends them."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        o = {"state": rng.uniform(-2, 2, OBS_DIM).astype(np.float32)}
        for k, (shape, dt) in CAMS.items():
            hi = 256 if dt == np.uint8 else 3000
            o[k] = rng.integers(0, hi, shape).astype(dt)
        out.append(o)
    return out


def reference(policies, model: str, seed: int, obs_seq: list[dict]) -> np.ndarray:
    """The same episode in process, one session alone."""
    p = policies[model]
    st = p.new_state(seed)
    acts = []
    with torch.no_grad():
        for o in obs_seq:
            batch = {k: torch.from_numpy(v.astype(np.int32) if v.dtype == np.uint16 else v)[None] for k, v in o.items()}
            a, _ = p.act(st, batch)
            acts.append(a[0].numpy())
    return np.stack(acts)


def test_models_lists_every_obs_key_with_shape_and_dtype(vserver):
    for where in (vserver.http, vserver.zenoh):
        ms = {m["name"]: m for m in list_models(where)}
        m = ms["cam-rgbd-rnrdp"]
        assert m["obs_keys"] == ["state", "front_rgb", "wrist_depth"]
        assert m["obs_spec"] == {
            "state": {"shape": [OBS_DIM], "dtype": "float32"},
            "front_rgb": {"shape": [32, 32, 3], "dtype": "uint8"},
            "wrist_depth": {"shape": [32, 32, 1], "dtype": "uint16"},
        }


@pytest.mark.parametrize("transport", ["http", "zenoh"])
@pytest.mark.parametrize("model", ["cam-rgbd-rnrdp", "camdp-rgbd-dp-ddim8"])
def test_image_episode_matches_inprocess(vserver, vpolicies, transport, model):
    obs = frames(10, seed=7)
    with PolicyClient(getattr(vserver, transport), model=model, seed=21) as pc:
        got = np.stack([pc.act(o) for o in obs])
    np.testing.assert_allclose(got, reference(vpolicies, model, 21, obs), **TOL)


def test_frames_change_the_action(vserver):
    """The images are used, not ignored: same state, other frames, other action."""
    a, b = frames(1, seed=1)[0], frames(1, seed=2)[0]
    b["state"] = a["state"]
    outs = []
    for o in (a, b):
        with PolicyClient(vserver.http, model="cam-rgbd-rnrdp", seed=5) as pc:
            outs.append(pc.act(o))
    assert not np.allclose(outs[0], outs[1])


def _bad(case: str) -> dict:
    o = frames(1, seed=99)[0]
    if case == "missing camera":
        del o["wrist_depth"]
    elif case == "extra camera":
        o["side_rgb"] = np.zeros((32, 32, 3), np.uint8)
    elif case == "wrong shape":
        o["front_rgb"] = np.zeros((32, 31, 3), np.uint8)
    elif case == "channels first":
        o["front_rgb"] = np.zeros((3, 32, 32), np.uint8)
    elif case == "wrong dtype":
        o["front_rgb"] = o["front_rgb"].astype(np.float32)
    elif case == "depth as uint8":
        o["wrist_depth"] = np.zeros((32, 32, 1), np.uint8)
    elif case == "image as list":
        o["front_rgb"] = o["front_rgb"].tolist()
    elif case == "bare state vector":
        o = o["state"]
    return o


# case -> what the message must name
BAD = {
    "missing camera": ["'wrist_depth'", "(32, 32, 1)", "uint16"],
    "extra camera": ["'side_rgb'", "'front_rgb' (32, 32, 3) uint8"],
    "wrong shape": ["'front_rgb'", "(32, 32, 3)", "uint8", "(32, 31, 3)"],
    "channels first": ["'front_rgb'", "(32, 32, 3)", "(3, 32, 32)"],
    "wrong dtype": ["'front_rgb'", "uint8", "float32"],
    "depth as uint8": ["'wrist_depth'", "uint16", "dtype uint8"],
    "image as list": ["'front_rgb'", "(32, 32, 3)", "dtype uint8"],  # the client makes it an int64 array
    "bare state vector": ["'front_rgb' (32, 32, 3) uint8", "'wrist_depth' (32, 32, 1) uint16"],
}


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_bad_images_are_refused_by_name_and_change_no_session(vserver, vpolicies, raw_for, transport):
    obs = frames(6, seed=11)
    want = reference(vpolicies, "cam-rgbd-rnrdp", 31, obs)
    with PolicyClient(getattr(vserver, transport), model="cam-rgbd-rnrdp", seed=31) as pc:
        got = [pc.act(obs[0]), pc.act(obs[1])]
        for case, needles in BAD.items():
            with pytest.raises(BadRequest) as ei:
                pc.act(_bad(case))
            err = ei.value
            assert getattr(err, "status", None) == 422, (case, err)
            assert getattr(err, "code", None) == "invalid_obs", (case, err)
            for n in needles:
                assert n in str(err), (case, n, str(err))
        # the session is exactly where the refused requests found it
        got += [pc.act(o) for o in obs[2:]]
    np.testing.assert_allclose(np.stack(got), want, **TOL)
    if transport == "http":  # a refused act on a new id creates no session
        raw = raw_for(vserver.http)
        try:
            st, rep, _ = raw.msg("POST", "/session/never-made/act", {"obs": _bad("wrong dtype"), "model": "cam-rgbd-rnrdp"})
            assert st == 422
            # a plain list (JSON) is not an image: frames travel as ndarrays
            o = {"state": [0.0] * OBS_DIM, "front_rgb": [[[0, 0, 0]]], "wrist_depth": [[[0]]]}
            st, rep, _ = raw.json("POST", "/session/never-made/act", {"obs": o, "model": "cam-rgbd-rnrdp"})
            assert st == 422 and "obs['front_rgb'] must be an ndarray of shape (32, 32, 3) dtype uint8" in str(rep), rep
            st, _, _ = raw.request("GET", "/session/never-made")
            assert st == 404
        finally:
            raw.close()


def test_image_sessions_batched_equal_each_alone(vserver, vpolicies):
    n_sessions, n_acts = 6, 8
    batches: list[int] = []

    def session(i: int, start):
        obs = frames(n_acts, seed=200 + i)
        with PolicyClient(vserver.http, model="cam-rgbd-rnrdp", seed=300 + i) as pc:
            start()
            out = []
            for o in obs:
                out.append(pc.act(o))
                batches.append(pc.last_timing["batch"])
            return np.stack(out)

    results = run_concurrent_sessions(n_sessions, session, timeout_s=180)
    for i in range(n_sessions):
        np.testing.assert_allclose(results[i], reference(vpolicies, "cam-rgbd-rnrdp", 300 + i, frames(n_acts, 200 + i)), **TOL)
    assert max(batches) > 1, "concurrent image sessions never shared a forward"


def test_json_clients_send_frames_as_base64_ndarray_maps(vserver, vpolicies, raw_for):
    """curl-style JSON carries an image as the ndarray map with base64 data."""
    import base64

    o = frames(1, seed=3)[0]
    body = {"model": "cam-rgbd-rnrdp", "seed": 8, "obs": {"state": o["state"].tolist()}}
    for k in CAMS:
        a = o[k]
        body["obs"][k] = {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape),
                          "data": base64.b64encode(a.tobytes()).decode()}
    raw = raw_for(vserver.http)
    try:
        st, rep, _ = raw.json("POST", "/session/json-cam/act", body)
    finally:
        raw.close()
    assert st == 200, rep
    np.testing.assert_allclose(np.asarray(rep["action"], np.float32), reference(vpolicies, "cam-rgbd-rnrdp", 8, [o])[0], **TOL)
    assert wire.MSGPACK  # the msgpack path is the tests above


_RENDER = r"""
import sys
import numpy as np
from rnrdp_sim.cameras import PROPRIO_DIMS, MujocoCamera, default_gl
default_gl()  # before mujoco is first imported
from rnrdp_sim.envs import make_env, resolve_env
env = make_env(resolve_env("Door"))
obs = env.reset(0)
u = env._env.unwrapped
try:
    cam = MujocoCamera(u.model, "vil_camera", 84, "rgb")
except RuntimeError as e:
    print(e)
    sys.exit(3)
rng = np.random.default_rng(0)
states, frames = [], []
for _ in range(6):
    frames.append(cam.render(u.data)["vil_camera_rgb"])
    states.append(np.asarray(obs, np.float32)[list(PROPRIO_DIMS["AdroitHandDoor-v1"])])
    obs = env.step(rng.uniform(env.action_low, env.action_high)).obs
np.savez(sys.argv[1], state=np.stack(states), rgb=np.stack(frames))
"""


@pytest.fixture(scope="module")
def door_frames(tmp_path_factory):
    """Real Door frames from MuJoCo's offscreen renderer (the visual demos' camera and size),
    with the proprioceptive state beside them.  Rendered in a child process: the GL backend
    must be chosen before mujoco is first imported, which another test may already have
    done here.  Skipped where no GL backend renders."""
    import subprocess
    import sys

    pytest.importorskip("mujoco")
    out = tmp_path_factory.mktemp("render") / "door.npz"
    r = subprocess.run([sys.executable, "-c", _RENDER, str(out)], capture_output=True, text=True, timeout=300)
    if r.returncode == 3:
        pytest.skip(f"no offscreen rendering here: {r.stdout.strip()}")
    assert r.returncode == 0, r.stderr[-2000:]
    z = np.load(out)
    return [{"state": s, "vil_camera_rgb": f} for s, f in zip(z["state"], z["rgb"])]


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_real_rendered_door_frames_through_a_real_server(tmp_path_factory, door_frames, transport):
    """A Door-camera model (84x84 uint8 from MuJoCo) served over both transports acts
    exactly as in process on real rendered frames."""
    from rnrdp.checkpoint import load_policy

    f0 = door_frames[0]
    assert f0["vil_camera_rgb"].shape == (84, 84, 3) and f0["vil_camera_rgb"].dtype == np.uint8
    assert f0["vil_camera_rgb"].std() > 5  # a picture, not a blank buffer
    d = tmp_path_factory.mktemp("door")
    ck = make_checkpoint(d / "doorcam.pt", "rnrdp", obs_dim=27, action_dim=28, task="doorcam", seed=6,
                         image_keys=["vil_camera_rgb"], image_shapes=[[84, 84, 3]], image_crop=(73, 73))
    zport = free_port()
    srv = ServerProcess(["--ckpt", ck, "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast",
                         "--zenoh-listen", f"tcp/127.0.0.1:{zport}", *SERVER_THREADS]).start()
    try:
        where = srv.http if transport == "http" else f"zenoh:tcp/127.0.0.1:{zport}"
        with PolicyClient(where, seed=9) as pc:
            got = np.stack([pc.act(o) for o in door_frames])
    finally:
        assert srv.stop() == 0, srv.log_tail()
    want = reference({"doorcam": load_policy(ck)}, "doorcam", 9, door_frames)
    np.testing.assert_allclose(got, want, **TOL)
