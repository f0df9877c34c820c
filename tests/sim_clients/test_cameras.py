"""Real rendered frames: Adroit through MuJoCo's offscreen renderer (MUJOCO_GL, EGL by
default), ManiSkill3's rgbd observation taken apart; keys, shapes and dtypes."""

from __future__ import annotations

import numpy as np
import pytest

from rnrdp_sim.cameras import MujocoCamera, depth_mm, image_keys, maniskill_frames, maniskill_state


def test_image_keys_and_depth_conversion():
    assert image_keys("cam", "rgb") == ("cam_rgb",)
    assert image_keys("cam", "rgbd") == ("cam_rgb", "cam_depth")
    with pytest.raises(ValueError, match="obs mode must be one of rgb, rgbd"):
        image_keys("cam", "depth")
    d = depth_mm(np.array([[0.5, np.nan], [70.0, -1.0]]))
    assert d.dtype == np.uint16 and d.shape == (2, 2, 1)
    assert d[..., 0].tolist() == [[500, 0], [65535, 0]]


@pytest.fixture(scope="module")
def door():
    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("mujoco")
    from rnrdp_sim.demos.adroit_common import make_env

    env = make_env("AdroitHandDoor-v1", 10)
    env.reset(seed=0)
    yield env
    env.close()


@pytest.mark.parametrize("size", [32, 84])
def test_adroit_rgbd_frame(door, size):
    cam = MujocoCamera(door.unwrapped.model, "vil_camera", size, "rgbd")
    try:
        frames = cam.render(door.unwrapped.data)
    finally:
        cam.close()
    assert set(frames) == {"vil_camera_rgb", "vil_camera_depth"}
    rgb, depth = frames["vil_camera_rgb"], frames["vil_camera_depth"]
    assert rgb.shape == (size, size, 3) and rgb.dtype == np.uint8
    assert depth.shape == (size, size, 1) and depth.dtype == np.uint16
    assert rgb.std() > 10  # a scene, not a blank buffer
    # the table and door are a metre or two from the camera, not 0 and not clipped
    assert 200 < np.median(depth) < 5000


def test_adroit_frames_follow_the_scene(door):
    """Moving the hand changes the picture: the frame is rendered from the live MjData."""
    u = door.unwrapped
    cam = MujocoCamera(u.model, "vil_camera", 48)
    before = cam.render(u.data)["vil_camera_rgb"].astype(int)
    qpos, qvel = u.data.qpos.copy(), u.data.qvel.copy()
    qpos[0] += 0.15  # the arm's slide joint
    u.set_state(qpos, qvel)
    after = cam.render(u.data)["vil_camera_rgb"].astype(int)
    cam.close()
    assert np.abs(after - before).mean() > 0.5


def test_unknown_camera_and_size_are_refused(door):
    with pytest.raises(ValueError, match="camera 'top' is not in the model; it has fixed, vil_camera"):
        MujocoCamera(door.unwrapped.model, "top", 84)
    with pytest.raises(ValueError, match=r"image size must be in \[8, 1024\]"):
        MujocoCamera(door.unwrapped.model, "vil_camera", 4)


def test_maniskill_rgbd_observation():
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mani_skill")
    import mani_skill.envs  # noqa: F401

    try:
        env = gym.make("PushT-v1", obs_mode="rgbd", sim_backend="cpu", control_mode="pd_ee_delta_pose",
                       sensor_configs=dict(width=40, height=40))
        obs, _ = env.reset(seed=0)
    except RuntimeError as exc:
        if any(m in str(exc).lower() for m in ("rendering device", "vulkan", "vk::")):
            pytest.skip(f"no Vulkan device for SAPIEN ({exc}): scripts/setup.sh installs lavapipe")
        raise
    frames = maniskill_frames(obs, "rgbd")
    state = maniskill_state(obs)
    env.close()
    assert frames["base_camera_rgb"].shape == (40, 40, 3) and frames["base_camera_rgb"].dtype == np.uint8
    assert frames["base_camera_depth"].shape == (40, 40, 1) and frames["base_camera_depth"].dtype == np.uint16
    assert frames["base_camera_rgb"].std() > 5 and frames["base_camera_depth"].max() > 0
    assert state.dtype == np.float32 and state.shape == (21,)  # qpos 7 + qvel 7 + tcp_pose 7


def test_adroit_camera_renders_from_any_thread(door):
    """Built in one thread, rendered in others (rnrdp-client --sessions steps each env in a
    worker thread): an EGL context bound to the building thread would fail with EGL_BAD_ACCESS."""
    import threading

    u = door.unwrapped
    cam = MujocoCamera(u.model, "vil_camera", 24)
    here = cam.render(u.data)["vil_camera_rgb"]
    got: list = []

    def work():
        try:
            got.append(cam.render(u.data)["vil_camera_rgb"])
        except Exception as e:  # noqa: BLE001 - reported below
            got.append(e)

    for _ in range(2):
        t = threading.Thread(target=work)
        t.start()
        t.join(timeout=60)
    cam.close()
    assert len(got) == 2 and all(isinstance(g, np.ndarray) for g in got), got
    np.testing.assert_array_equal(got[0], here)
    np.testing.assert_array_equal(got[1], here)
