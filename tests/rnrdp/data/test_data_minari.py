"""Minari dataset loading, on datasets Minari's own writer makes.

minari.DataCollector needs jax (the ``minari[create]`` extra).  Without it the
episodes are stepped by hand and written with ``minari.create_dataset_from_buffers``,
which goes through the same HDF5 storage, so the files on disk are the same layout.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from rnrdp.data import DatasetError, check_task, detect_format, load_demos, load_minari

DATASET_ID = "rnrdptest/relocate/random-v0"
STEPS = 6
EPISODES = 3


def _make_env():
    gym = pytest.importorskip("gymnasium")
    try:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        return gym.make("AdroitHandRelocate-v1", max_episode_steps=STEPS), "AdroitHandRelocate-v1"
    except Exception:  # gymnasium-robotics or mujoco missing: any registered Box env will do
        return gym.make("Pendulum-v1", max_episode_steps=STEPS), "Pendulum-v1"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """(dataset directory, env id): a real Minari dataset of random episodes."""
    minari = pytest.importorskip("minari")
    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    try:
        env, env_id = _make_env()
        env.action_space.seed(0)
        common = dict(
            dataset_id=DATASET_ID, algorithm_name="random", author="rnrdp tests",
            author_email="tests@example.invalid", code_permalink="local", eval_env=env_id,
            description="random actions for loader tests",
        )
        if importlib.util.find_spec("jax") is not None:
            env = minari.DataCollector(env)
            for ep in range(EPISODES):
                env.reset(seed=ep)
                done = False
                while not done:
                    _, _, term, trunc, _ = env.step(env.action_space.sample())
                    done = term or trunc
            minari.create_dataset_from_collector_env(collector_env=env, **common)
        else:
            from minari.data_collector import EpisodeBuffer

            buffers = []
            for ep in range(EPISODES):
                obs, _ = env.reset(seed=ep)
                o, a, r, te, tr = [obs], [], [], [], []
                done = False
                while not done:
                    act = env.action_space.sample()
                    obs, rew, term, trunc, _ = env.step(act)
                    o.append(obs), a.append(act), r.append(rew), te.append(term), tr.append(trunc)
                    done = term or trunc
                buffers.append(EpisodeBuffer(
                    seed=ep, observations=np.stack(o), actions=np.stack(a), rewards=r,
                    terminations=te, truncations=tr,
                ))
            minari.create_dataset_from_buffers(buffer=buffers, env=env, **common)
        env.close()
    finally:
        mp.undo()
    return root / DATASET_ID, env_id


@pytest.fixture
def copy(dataset, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(dataset[0], dst)
    return dst


def test_written_layout(dataset):
    path, env_id = dataset
    h5 = path / "data" / "main_data.hdf5"
    assert h5.is_file() and (path / "data" / "metadata.json").is_file()
    with h5py.File(h5) as f:
        assert sorted(f.keys()) == [f"episode_{i}" for i in range(EPISODES)]
        g = f["episode_0"]
        assert {"observations", "actions", "rewards", "terminations", "truncations"} <= set(g)
        assert g["observations"].shape[0] == g["actions"].shape[0] + 1
    meta = json.loads((path / "data" / "metadata.json").read_text())
    assert json.loads(meta["env_spec"])["id"] == env_id  # a JSON string inside the JSON


@pytest.mark.parametrize("which", ["dir", "data-dir", "hdf5"])
def test_load(dataset, which):
    path, env_id = dataset
    target = {"dir": path, "data-dir": path / "data", "hdf5": path / "data" / "main_data.hdf5"}[which]
    assert detect_format(target) == "minari"
    demos = load_demos(target)
    assert demos.env_id == env_id
    assert demos.control_mode is None
    assert len(demos.episodes) == EPISODES
    assert demos.num_transitions == EPISODES * STEPS
    for e in demos.episodes:
        assert len(e.obs) == len(e.actions) + 1 == STEPS + 1
        assert e.obs.dtype == np.float32  # Adroit stores float64 observations
    if env_id == "AdroitHandRelocate-v1":
        assert (demos.obs_dim, demos.act_dim) == (39, 30)
    with h5py.File(path / "data" / "main_data.hdf5") as f:
        np.testing.assert_allclose(demos.episodes[2].actions, f["episode_2/actions"][()])
    check_task(demos, env_id, None)
    with pytest.raises(DatasetError, match="env id"):
        check_task(demos, "AdroitHandDoor-v1", None)
    with pytest.raises(DatasetError, match="control mode"):
        check_task(demos, env_id, "pd_ee_delta_pos")


def test_max_episodes(dataset):
    assert len(load_demos(dataset[0], max_episodes=1).episodes) == 1


def test_legacy_attrs_metadata(copy, dataset):
    # Minari < 0.5 kept the metadata as attributes of main_data.hdf5, no metadata.json.
    meta_path = copy / "data" / "metadata.json"
    spec = json.loads(meta_path.read_text())["env_spec"]
    meta_path.unlink()
    with h5py.File(copy / "data" / "main_data.hdf5", "a") as f:
        f.attrs["env_spec"] = spec
    assert load_demos(copy).env_id == dataset[1]


def _rewrite(h5: Path, key: str, fn) -> None:
    with h5py.File(h5, "a") as f:
        value = f[key][()]
        del f[key]
        new = fn(value)
        if new is not None:
            f[key] = new


@pytest.mark.parametrize(
    "key, fn, pattern",
    [
        ("episode_1/actions", lambda v: None, r"episode_1/actions' is missing"),
        ("episode_0/observations", lambda v: None, r"episode_0/observations' is missing"),
        ("episode_2/observations", lambda v: v[:-1], r"episode_2/observations.*rows, expected"),
        ("episode_1/actions", lambda v: np.where(np.arange(v.size).reshape(v.shape) == 3, np.inf, v),
         r"episode_1/actions.*NaN/inf"),
        ("episode_0/actions", lambda v: v.astype("S8"), r"episode_0/actions.*not numeric"),
    ],
    ids=["no-actions", "no-observations", "short-observations", "inf", "strings"],
)
def test_bad_episode(copy, key, fn, pattern):
    h5 = copy / "data" / "main_data.hdf5"
    _rewrite(h5, key, fn)
    with pytest.raises(DatasetError, match=pattern) as info:
        load_demos(copy)
    assert str(h5) in str(info.value)


def test_bad_metadata(copy):
    (copy / "data" / "metadata.json").write_text('{"env_spec": "{broken"}')
    with pytest.raises(DatasetError, match=r"metadata\.json: key 'env_spec' is not valid JSON"):
        load_demos(copy)


def test_no_episodes(copy):
    h5 = copy / "data" / "main_data.hdf5"
    with h5py.File(h5, "w"):
        pass
    with pytest.raises(DatasetError, match=r"main_data\.hdf5.*episode_0"):
        load_minari(copy)
    with pytest.raises(DatasetError, match=r"main_data\.hdf5"):
        load_demos(copy)


def test_dir_without_data(tmp_path):
    with pytest.raises(DatasetError, match=r"data/main_data\.hdf5"):
        load_demos(tmp_path)


def test_find_dataset_under_a_datasets_root(dataset, tmp_path):
    """``rnrdp-demos adroit --out ROOT`` writes ROOT/rnrdp/<task>/<expert>-v0: the root is
    accepted when it holds one dataset (or one for the env); several are named."""
    from rnrdp.data import find_dataset

    path, env_id = dataset
    root = tmp_path / "root"
    one = root / "rnrdp" / "relocate" / "observed-v0"
    shutil.copytree(path, one)
    assert find_dataset(root) == (one, f"the only Minari dataset under {root}")
    assert find_dataset(one) == (one, None) and find_dataset(one / "data" / "main_data.hdf5")[1] is None
    assert len(load_demos(find_dataset(root)[0]).episodes) == EPISODES
    other = root / "rnrdp" / "door" / "observed-v0"
    shutil.copytree(path, other)
    meta = json.loads((other / "data" / "metadata.json").read_text())
    meta["env_spec"] = json.dumps({**json.loads(meta["env_spec"]), "id": "SomethingElse-v0"})
    (other / "data" / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"holds 2 Minari datasets: rnrdp/door/observed-v0, rnrdp/relocate/observed-v0;"):
        find_dataset(root)
    assert find_dataset(root, env_id) == (one, f"the only Minari dataset for {env_id} under {root}")
    with pytest.raises(DatasetError, match="none for AdroitHandPen-v1"):
        find_dataset(root, "AdroitHandPen-v1")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert find_dataset(empty) == (empty, None)
    with pytest.raises(DatasetError, match="must be a Minari dataset"):
        detect_format(empty)
