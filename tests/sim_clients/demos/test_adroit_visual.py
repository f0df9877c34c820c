"""``rnrdp-demos adroit --obs rgbd``: one real Door episode with rendered frames, in the
Minari layout with dict observations, read back by minari itself and by rnrdp's loader."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
minari = pytest.importorskip("minari")

from rnrdp.data import find_dataset, load_demos  # noqa: E402
from rnrdp_sim.demos import cli  # noqa: E402

SIZE = 32


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("advis")
    assert cli.main(["adroit", "--env", "Door", "--n", "1", "--seed", "0", "--obs", "rgbd", "--size", str(SIZE),
                     "--compression", "lzf", "--out", str(root), "--no-progress"]) == 0
    return root


def test_layout(written):
    ds, _ = find_dataset(written, "AdroitHandDoor-v1")
    assert ds == written / "rnrdp" / "door" / "observed-rgbd-32-v0"
    with h5py.File(ds / "data" / "main_data.hdf5") as f:
        assert json.loads(f.attrs["state_dims"]) == list(range(27)) and f.attrs["camera"] == "vil_camera"
        o = f["episode_0/observations"]
        t1 = f["episode_0/actions"].shape[0] + 1
        assert o["vil_camera_rgb"].shape == (t1, SIZE, SIZE, 3) and o["vil_camera_rgb"].dtype == np.uint8
        assert o["vil_camera_rgb"].chunks == (1, SIZE, SIZE, 3) and o["vil_camera_rgb"].compression == "lzf"
        assert o["vil_camera_depth"].shape == (t1, SIZE, SIZE, 1) and o["vil_camera_depth"].dtype == np.uint16
        # the kept state is the hand's joint positions, qpos[1:28] (Door's obs starts with them)
        np.testing.assert_allclose(o["state"][()], f["episode_0/infos/state/qpos"][:, 1:28], rtol=0, atol=1e-6)
    meta = json.loads((ds / "data" / "metadata.json").read_text())
    assert meta["total_episodes"] == 1 and meta["total_steps"] == t1 - 1 and meta["jpeg_encoding"] is False


def test_minari_reads_it(written, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(written))
    ds = minari.load_dataset("rnrdp/door/observed-rgbd-32-v0")
    ep = next(iter(ds.iterate_episodes()))
    assert set(ep.observations) == {"state", "vil_camera_rgb", "vil_camera_depth"}
    assert ep.observations["vil_camera_rgb"].shape[1:] == (SIZE, SIZE, 3)
    assert ds.recover_environment().spec.id == "AdroitHandDoor-v1"


def test_frames_match_the_recorded_states(written):
    """Row k's frame is what the camera sees in the env state recorded at row k."""
    from rnrdp_sim.cameras import MujocoCamera
    from rnrdp_sim.demos.adroit import make_task_env

    demos = load_demos(find_dataset(written)[0])
    assert demos.obs_dim == 27 and demos.act_dim == 28
    ep = demos.episodes[0]
    rows = np.array([0, len(ep.actions) // 2, len(ep.actions)])
    stored = ep.images["vil_camera_rgb"].read(rows)
    with h5py.File(demos.source) as f:
        states = {k: f[f"episode_0/infos/state/{k}"][()] for k in ("qpos", "qvel", "door_body_pos")}
    env = make_task_env("Door")
    env.reset(seed=0)
    u = env.unwrapped
    cam = MujocoCamera(u.model, "vil_camera", SIZE)
    try:
        for i, row in enumerate(rows):
            u.set_env_state({k: v[row] for k, v in states.items()})
            again = cam.render(u.data)["vil_camera_rgb"]
            assert np.abs(again.astype(int) - stored[i].astype(int)).mean() < 1.0
    finally:
        cam.close()
        env.close()
    assert np.abs(stored[0].astype(int) - stored[-1].astype(int)).mean() > 1.0  # the door moved


def test_visual_options_refused_with_eval_only(tmp_path):
    with pytest.raises(SystemExit, match="--eval-only and --check work on --obs state"):
        cli.main(["adroit", "--env", "Door", "--n", "1", "--obs", "rgb", "--eval-only", "--out", str(tmp_path)])


def test_unknown_camera_is_one_line(tmp_path):
    with pytest.raises(SystemExit, match="camera 'top' is not in the model"):
        cli.main(["adroit", "--env", "Door", "--n", "1", "--obs", "rgb", "--camera", "top", "--out", str(tmp_path)])
