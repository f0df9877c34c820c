"""``rnrdp-demos maniskill-visual`` on a small real replay: two PushT episodes recorded with
ManiSkill's RecordEpisode (state obs), replayed to rgbd 32x32 by ManiSkill's own
replay_trajectory, then read by the ManiSkill loader (frames lazily, depth as uint16)."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from rnrdp.data import DatasetError, load_demos
from rnrdp.data.frames import HDF5Frames

pytest.importorskip("mani_skill")
from rnrdp_sim.demos import cli  # noqa: E402

ENV_ID, CONTROL_MODE, STEPS, SIZE = "PushT-v1", "pd_ee_delta_pose", 3, 32


def _record_state(out: Path) -> Path:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers import RecordEpisode

    try:
        env = gym.make(ENV_ID, obs_mode="state", control_mode=CONTROL_MODE, sim_backend="cpu")
    except RuntimeError as exc:
        if any(m in str(exc).lower() for m in ("rendering device", "vulkan", "vk::")):
            pytest.skip(f"SAPIEN found no usable Vulkan device ({exc}): scripts/setup.sh installs lavapipe")
        raise
    env = RecordEpisode(env, output_dir=str(out), trajectory_name="trajectory", save_video=False, save_on_reset=True)
    for ep in range(2):
        env.reset(seed=ep)
        env.action_space.seed(ep)
        for _ in range(STEPS):
            env.step(env.action_space.sample())
    env.close()
    return out / "trajectory.h5"


@pytest.fixture(scope="module")
def replayed(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("msvis")
    traj = _record_state(root)
    out = root / "rgbd"
    assert cli.main(["maniskill-visual", "--traj", str(traj), "--obs", "rgbd", "--size", str(SIZE),
                     "--out", str(out), "--allow-failure"]) == 0
    (h5,) = out.glob("trajectory.rgbd.*.h5")
    assert sorted(p.name for p in out.iterdir()) == [h5.name, h5.with_suffix(".json").name]  # link and json gone
    return h5


def test_replayed_frames_load_lazily(replayed):
    demos = load_demos(replayed)
    assert (demos.env_id, demos.control_mode, len(demos)) == (ENV_ID, CONTROL_MODE, 2)
    assert demos.image_keys == {"base_camera_depth": ((SIZE, SIZE, 1), "uint16"),
                                "base_camera_rgb": ((SIZE, SIZE, 3), "uint8")}
    with h5py.File(replayed) as f:
        o = f["traj_0/obs"]
        want_state = np.concatenate([o["agent/qpos"][()], o["agent/qvel"][()], o["extra/tcp_pose"][()]], axis=1)
        raw_depth = o["sensor_data/base_camera/depth"][()]
        assert raw_depth.dtype == np.int16  # ManiSkill's own depth dtype; the loader reads uint16
    ep = demos.episodes[0]
    np.testing.assert_array_equal(ep.obs, want_state)
    assert all(isinstance(v, HDF5Frames) for v in ep.images.values())
    rgb = ep.images["base_camera_rgb"].read(np.arange(STEPS + 1))
    assert rgb.shape == (STEPS + 1, SIZE, SIZE, 3) and rgb.dtype == np.uint8 and rgb.std() > 5  # a real scene
    depth = ep.images["base_camera_depth"].read(np.array([0]))
    assert depth.dtype == np.uint16 and depth.max() > 0
    np.testing.assert_array_equal(depth[0], np.clip(raw_depth[0], 0, None).astype(np.uint16))


@pytest.fixture
def copy(replayed, tmp_path):
    h5 = tmp_path / replayed.name
    shutil.copy(replayed, h5)
    shutil.copy(replayed.with_suffix(".json"), h5.with_suffix(".json"))
    return h5


@pytest.mark.parametrize(
    "fn, pattern",
    [
        (lambda f: f["traj_1/obs"].pop("agent"), r"'traj_1/obs/agent' is missing"),
        (lambda f: f["traj_0/obs/sensor_data/base_camera"].create_dataset("segmentation", data=np.zeros((4, 2, 2, 1))),
         r"'traj_0/obs/sensor_data/base_camera/segmentation' is not a camera stream"),
        (lambda f: (f["traj_0/obs/sensor_data/base_camera"].pop("rgb"),
                    f["traj_0/obs/sensor_data/base_camera"].create_dataset("rgb", data=np.zeros((4, SIZE, SIZE, 3), np.float32))),
         r"'traj_0/obs/sensor_data/base_camera/rgb' must be \(T\+1, H, W, 3\) uint8, got .*float32"),
        (lambda f: (f["traj_1/obs/sensor_data/base_camera"].pop("depth"),
                    f["traj_1/obs/sensor_data/base_camera"].create_dataset("depth", data=np.zeros((2, SIZE, SIZE, 1), np.int16))),
         r"'traj_1/obs/sensor_data/base_camera/depth' has 2 frames, expected 4"),
        (lambda f: f["traj_1/obs/sensor_data/base_camera"].pop("depth"),
         r"'traj_\*/obs' camera keys or frame shapes differ"),
    ],
    ids=["no-agent", "segmentation", "float-rgb", "short-depth", "camera-stream-missing-in-one"],
)
def test_bad_camera_layouts_name_file_and_key(copy, fn, pattern):
    with h5py.File(copy, "a") as f:
        fn(f)
    with pytest.raises(DatasetError, match=pattern) as info:
        load_demos(copy)
    assert str(copy) in str(info.value)


def test_missing_json_is_one_clear_error(tmp_path, capsys):
    h5 = tmp_path / "t.h5"
    h5.write_bytes(b"")
    assert cli.main(["maniskill-visual", "--traj", str(h5), "--out", str(tmp_path / "o")]) == 2
    assert "needs the .h5 and its .json beside it" in capsys.readouterr().err
