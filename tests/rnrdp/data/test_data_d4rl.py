"""D4RL flat HDF5 files, format detection, and the Episode/DemoSet/check_task API."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from rnrdp.data import DatasetError, DemoSet, Episode, check_task, detect_format, load_d4rl, load_demos

N, OBS, ACT = 23, 39, 30


def _write(path: Path, **datasets) -> Path:
    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            f[k] = v
    return path


def _flat(tmp_path: Path, name="flat.hdf5", **over) -> Path:
    rng = np.random.default_rng(0)
    data = dict(
        observations=rng.normal(size=(N, OBS)),
        actions=rng.uniform(-1, 1, size=(N, ACT)).astype(np.float32),
        rewards=rng.normal(size=N),
        terminals=np.zeros(N, bool),
        timeouts=np.zeros(N, bool),
    )
    data["terminals"][[4]] = True
    data["timeouts"][[9, 15]] = True
    data.update(over)
    return _write(tmp_path / name, **{k: v for k, v in data.items() if v is not None})


def test_flat_episodes_split_at_terminals_and_timeouts(tmp_path):
    path = _flat(tmp_path)
    assert detect_format(path) == "d4rl"
    demos = load_demos(path)
    assert [len(e) for e in demos.episodes] == [5, 5, 6, 7]  # ends after rows 4, 9, 15; tail 16..22
    assert demos.env_id is None and demos.control_mode is None
    assert (demos.obs_dim, demos.act_dim) == (OBS, ACT)
    assert demos.num_transitions == N
    for e in demos.episodes:
        assert len(e.obs) == len(e.actions)
        assert e.obs.dtype == np.float32
    with h5py.File(path) as f:
        np.testing.assert_allclose(demos.episodes[1].obs, f["observations"][5:10].astype(np.float32))
    check_task(demos, "AdroitHandRelocate-v1", None)  # nothing recorded, nothing to refuse
    assert len(load_demos(path, max_episodes=2).episodes) == 2


def test_flat_without_boundaries_is_one_episode(tmp_path):
    demos = load_demos(_flat(tmp_path, terminals=None, timeouts=None))
    assert [len(e) for e in demos.episodes] == [N]


def test_flat_last_row_terminal(tmp_path):
    term = np.zeros(N, bool)
    term[[10, N - 1]] = True
    demos = load_demos(_flat(tmp_path, terminals=term, timeouts=None))
    assert [len(e) for e in demos.episodes] == [11, N - 11]


@pytest.mark.parametrize(
    "over, pattern",
    [
        (dict(actions=None), r"key 'actions' is missing"),
        (dict(observations=None), r"key 'observations' is missing"),
        (dict(observations=np.zeros((N - 1, OBS))), r"key 'observations' has 22 rows, expected 23"),
        (dict(terminals=np.zeros(N + 2, bool)), r"key 'terminals' has shape"),
        (dict(actions=np.full((N, ACT), np.nan, np.float32)), r"key 'actions' holds NaN"),
        (dict(observations=np.zeros((N, 3, 13))), r"key 'observations' must be 2-D"),
        (dict(actions=np.zeros((0, ACT)), observations=np.zeros((0, OBS)), terminals=None,
              timeouts=None), r"key 'actions' is empty"),
    ],
    ids=["no-actions", "no-observations", "short-observations", "bad-terminals", "nan", "rank", "empty"],
)
def test_flat_bad(tmp_path, over, pattern):
    path = _flat(tmp_path, **over)
    with pytest.raises(DatasetError, match=pattern) as info:
        load_demos(path)
    assert str(path) in str(info.value)


def test_flat_observations_group(tmp_path):
    path = tmp_path / "grp.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("observations")["pos"] = np.zeros((N, 3))
        f["actions"] = np.zeros((N, ACT))
    with pytest.raises(DatasetError, match=r"grp\.hdf5: key 'observations' is a group"):
        load_d4rl(path)


# ---------------------------------------------------------------- detection and bad files


def test_not_hdf5(tmp_path):
    path = tmp_path / "notes.h5"
    path.write_text("this is not an HDF5 file\n")
    with pytest.raises(DatasetError, match=r"notes\.h5: not a readable HDF5"):
        load_demos(path)


def test_missing_path(tmp_path):
    with pytest.raises(DatasetError, match=r"nope\.h5: no such file"):
        load_demos(tmp_path / "nope.h5")


def test_empty_hdf5(tmp_path):
    path = _write(tmp_path / "empty.h5")
    with pytest.raises(DatasetError, match=r"empty\.h5: key 'traj_0' / 'episode_0' / 'observations'"):
        load_demos(path)


def test_unknown_layout(tmp_path):
    path = _write(tmp_path / "other.h5", images=np.zeros((2, 2)))
    with pytest.raises(DatasetError, match=r"other\.h5.*top-level keys: images"):
        load_demos(path)


def test_truncated(tmp_path):
    path = _flat(tmp_path)
    data = path.read_bytes()
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(DatasetError, match=r"cut\.hdf5"):
        load_demos(cut)


def test_dataset_error_is_value_error():
    assert issubclass(DatasetError, ValueError)


# ---------------------------------------------------------------- the dataclasses


def _ep(t=3, o=4, a=2, extra=1):
    return Episode(obs=np.zeros((t + extra, o), np.float32), actions=np.zeros((t, a), np.float32))


def test_episode_validation():
    assert len(_ep()) == 3
    _ep(extra=0)
    with pytest.raises(ValueError):
        _ep(extra=2)
    with pytest.raises(ValueError):
        Episode(obs=np.zeros((4, 4)), actions=np.zeros((3, 2), np.float32))  # float64
    with pytest.raises(ValueError):
        _ep(t=0)
    with pytest.raises(AttributeError):
        _ep().obs = None  # frozen


def test_demoset_properties_and_check_task():
    ds = DemoSet(episodes=(_ep(), _ep(t=5)), env_id="StackCube-v1", control_mode="pd_ee_delta_pos",
                 source="x.h5", sha256="0" * 64)
    assert (ds.obs_dim, ds.act_dim, ds.num_transitions, len(ds)) == (4, 2, 8, 2)
    assert "StackCube-v1" in repr(ds)
    with pytest.raises(ValueError):
        DemoSet(episodes=(_ep(), _ep(a=3)), env_id=None, control_mode=None, source="x", sha256="")
    with pytest.raises(ValueError):
        DemoSet(episodes=(), env_id=None, control_mode=None, source="x", sha256="")
    check_task(ds, "StackCube-v1", "pd_ee_delta_pos")
    with pytest.raises(DatasetError, match=r"x\.h5: .*env id 'StackCube-v1' \(task wants 'PushCube-v1'\)"):
        check_task(ds, "PushCube-v1", "pd_ee_delta_pos")
