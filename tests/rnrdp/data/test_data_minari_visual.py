"""Minari datasets with dict observations (``state`` + camera frames), the layout
``rnrdp-demos adroit --obs rgb|rgbd`` writes: frames are read lazily, bad layouts fail
naming the file and the key."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from rnrdp.data import DatasetError, load_demos
from rnrdp.data.frames import HDF5Frames

T, H, W, C_S, C_A = 5, 12, 10, 4, 3


def _frames(ep: int, channels: int, dtype) -> np.ndarray:
    """Frames whose every pixel encodes (episode, row): what a read returns is checkable."""
    rows = np.arange(T + 1, dtype=np.int64)[:, None, None, None]
    return np.broadcast_to(ep * 50 + rows, (T + 1, H, W, channels)).astype(dtype)


def write_visual(root: Path, *, episodes: int = 2, depth: bool = True, compression: str | None = None) -> Path:
    """A dataset directory in the Minari layout with dict observations; returns it."""
    data = root / "rnrdp" / "door" / "vis-v0" / "data"
    data.mkdir(parents=True)
    (data / "metadata.json").write_text(json.dumps({
        "total_episodes": episodes, "total_steps": episodes * T, "data_format": "hdf5", "jpeg_encoding": False,
        "env_spec": json.dumps({"id": "AdroitHandDoor-v1"}),
    }))
    with h5py.File(data / "main_data.hdf5", "w") as f:
        f.attrs["state_dims"] = json.dumps(list(range(C_S)))
        for ep in range(episodes):
            g = f.create_group(f"episode_{ep}")
            g.attrs.update(id=ep, seed=ep, total_steps=T)
            o = g.create_group("observations")
            o["state"] = np.full((T + 1, C_S), ep, np.float32)
            o.create_dataset("cam_rgb", data=_frames(ep, 3, np.uint8), chunks=(1, H, W, 3), compression=compression)
            if depth:
                o.create_dataset("cam_depth", data=_frames(ep, 1, np.uint16) * 10, chunks=(1, H, W, 1),
                                 compression=compression)
            g["actions"] = np.zeros((T, C_A), np.float32)
            for k in ("rewards", "terminations", "truncations"):
                g[k] = np.zeros(T)
    return data.parent


@pytest.mark.parametrize("compression", [None, "gzip", "lzf"])
def test_dict_observations_load_state_now_frames_later(tmp_path, compression):
    ds = write_visual(tmp_path, compression=compression)
    demos = load_demos(ds)
    assert demos.env_id == "AdroitHandDoor-v1" and demos.obs_dim == C_S and demos.act_dim == C_A
    assert demos.image_keys == {"cam_depth": ((H, W, 1), "uint16"), "cam_rgb": ((H, W, 3), "uint8")}
    ep1 = demos.episodes[1]
    assert ep1.obs.dtype == np.float32 and np.all(ep1.obs == 1)
    assert all(isinstance(v, HDF5Frames) for v in ep1.images.values())
    # Lazy: frames changed on disk after loading are what a read returns.
    h5 = ds / "data" / "main_data.hdf5"
    with h5py.File(h5, "a") as f:
        f["episode_1/observations/cam_rgb"][3] = 77
    got = ep1.images["cam_rgb"].read(np.array([3, 0, 3, 5]))
    assert got.shape == (4, H, W, 3) and got.dtype == np.uint8
    assert (got[0] == 77).all() and (got[2] == 77).all() and (got[1] == 50).all() and (got[3] == 55).all()
    assert (ep1.images["cam_depth"].read(np.array([2]))[0] == 520).all()


def test_state_only_and_rgb_only(tmp_path):
    demos = load_demos(write_visual(tmp_path, depth=False, episodes=1))
    assert list(demos.image_keys) == ["cam_rgb"]


def _edit(ds: Path, fn) -> Path:
    h5 = ds / "data" / "main_data.hdf5"
    with h5py.File(h5, "a") as f:
        fn(f)
    return h5


@pytest.mark.parametrize(
    "fn, pattern",
    [
        (lambda f: f["episode_1/observations"].pop("state"), r"'episode_1/observations/state' is missing"),
        (lambda f: f["episode_0/observations"].create_dataset("object_pose", data=np.zeros((T + 1, 7))),
         r"'episode_0/observations/object_pose' is not 'state' nor a camera stream"),
        (lambda f: (f["episode_0/observations"].pop("cam_rgb"),
                    f["episode_0/observations"].create_dataset("cam_rgb", data=np.zeros((T + 1, H, W, 3), np.float32))),
         r"'episode_0/observations/cam_rgb' must be \(T\+1, H, W, 3\) uint8, got .*float32"),
        (lambda f: (f["episode_1/observations"].pop("cam_depth"),
                    f["episode_1/observations"].create_dataset("cam_depth", data=np.zeros((T, H, W, 1), np.uint16))),
         r"'episode_1/observations/cam_depth' has 5 frames, expected 6"),
        (lambda f: f["episode_1/observations"].pop("cam_depth"),
         r"'episode_\*/observations' camera keys or frame shapes differ between episodes"),
        (lambda f: f["episode_0/observations"].create_group("nested_rgb"),
         r"'episode_0/observations/nested_rgb' must be .*got a group"),
    ],
    ids=["no-state", "object-pose", "float-rgb", "short-depth", "camera-missing-in-one-episode", "nested-group"],
)
def test_bad_visual_layouts_name_file_and_key(tmp_path, fn, pattern):
    h5 = _edit(write_visual(tmp_path), fn)
    with pytest.raises(DatasetError, match=pattern) as info:
        load_demos(h5.parent.parent)
    assert str(h5) in str(info.value)
