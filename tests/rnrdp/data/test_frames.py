"""Lazy camera frames: HDF5 reads by index, and the Episode / DemoSet checks on them."""

import h5py
import numpy as np
import pytest

from rnrdp.data.episodes import DemoSet, Episode
from rnrdp.data.frames import ArrayFrames, HDF5Frames, image_kind


def _frames_file(tmp_path, n=6):
    path = tmp_path / "frames.h5"
    data = np.arange(n * 4 * 4 * 3, dtype=np.uint32).astype(np.uint8).reshape(n, 4, 4, 3)
    with h5py.File(path, "w") as f:
        f.create_dataset("episode_0/cam_rgb", data=data, chunks=(1, 4, 4, 3))
    with h5py.File(path, "r") as f:
        return HDF5Frames.of(path, f["episode_0/cam_rgb"]), data


def test_hdf5_frames_read_any_order_with_repeats(tmp_path):
    frames, data = _frames_file(tmp_path)
    idx = np.array([4, 0, 4, 2])
    np.testing.assert_array_equal(frames.read(idx), data[idx])
    assert frames.read(np.array([], dtype=np.int64)).shape == (0, 4, 4, 3)
    with pytest.raises(IndexError, match="out of range"):
        frames.read(np.array([6]))


def test_episode_checks_frame_count_dtype_and_key(tmp_path):
    frames, _ = _frames_file(tmp_path)
    obs, act = np.zeros((6, 3), np.float32), np.zeros((5, 2), np.float32)
    ep = Episode(obs, act, images={"cam_rgb": frames})
    assert DemoSet((ep,), None, None, "x", "0").image_keys == {"cam_rgb": ((4, 4, 3), "uint8")}
    with pytest.raises(ValueError, match="6 frames, expected 7"):
        Episode(np.zeros((7, 3), np.float32), np.zeros((6, 2), np.float32), images={"cam_rgb": frames})
    with pytest.raises(ValueError, match="uint16"):
        Episode(obs, act, images={"cam_depth": ArrayFrames(np.zeros((6, 4, 4, 1), np.float32))})
    with pytest.raises(ValueError, match="must end in"):
        image_kind("cam")


def test_demoset_refuses_mixed_cameras(tmp_path):
    frames, _ = _frames_file(tmp_path)
    obs, act = np.zeros((6, 3), np.float32), np.zeros((5, 2), np.float32)
    with pytest.raises(ValueError, match="image keys"):
        DemoSet((Episode(obs, act, images={"cam_rgb": frames}), Episode(obs, act)), None, None, "x", "0")
