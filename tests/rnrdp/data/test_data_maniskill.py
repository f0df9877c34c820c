"""ManiSkill3 trajectory loading, on files ManiSkill's own RecordEpisode writes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from rnrdp.data import DatasetError, check_task, detect_format, load_demos, load_maniskill

ENV_ID = "StackCube-v1"
CONTROL_MODE = "pd_ee_delta_pos"
EPISODE_LENGTHS = (5, 7, 4)


# What SAPIEN / Vulkan say when there is no usable device ("failed to find a rendering
# device", "vk::createInstanceUnique: ErrorIncompatibleDriver", ...).
_NO_DEVICE = ("rendering device", "vulkan", "vk::", "driver")


def _record(out_dir: Path, name: str, obs_mode: str) -> Path:
    """Record 3 random-action episodes with ManiSkill's RecordEpisode."""
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mani_skill")
    try:
        import mani_skill.envs  # noqa: F401
        from mani_skill.utils.wrappers import RecordEpisode

        env = gym.make(ENV_ID, obs_mode=obs_mode, control_mode=CONTROL_MODE, sim_backend="cpu")
        env = RecordEpisode(
            env, output_dir=str(out_dir), trajectory_name=name, save_video=False,
            save_on_reset=True,
        )
        for ep, steps in enumerate(EPISODE_LENGTHS):
            env.reset(seed=ep)
            env.action_space.seed(ep)
            for _ in range(steps):
                env.step(env.action_space.sample())
        env.close()  # flushes the last episode
    except RuntimeError as exc:
        if any(m in str(exc).lower() for m in _NO_DEVICE):
            pytest.skip(
                f"SAPIEN found no usable Vulkan device ({exc}); ManiSkill needs one even for "
                "state obs: install Mesa >= 25 lavapipe (scripts/setup.sh)"
            )
        raise
    return out_dir / f"{name}.h5"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A real ManiSkill .h5/.json pair: StackCube-v1, state obs, 3 random episodes."""
    return _record(tmp_path_factory.mktemp("maniskill"), "random", "state")


@pytest.fixture
def copy(recorded, tmp_path):
    """A fresh copy of the recorded pair, to damage."""

    def make(name: str = "demo") -> Path:
        h5 = tmp_path / f"{name}.h5"
        shutil.copy(recorded, h5)
        shutil.copy(recorded.with_suffix(".json"), h5.with_suffix(".json"))
        return h5

    return make


def _edit_json(h5: Path, fn) -> None:
    path = h5.with_suffix(".json")
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_recorded_layout_is_what_the_loader_expects(recorded):
    # Pin ManiSkill's layout: traj_N groups, obs one row longer than actions.
    with h5py.File(recorded) as f:
        assert sorted(f.keys()) == ["traj_0", "traj_1", "traj_2"]
        g = f["traj_0"]
        assert {"obs", "actions", "terminated", "truncated", "env_states"} <= set(g.keys())
        assert g["obs"].shape == (EPISODE_LENGTHS[0] + 1, 48)
        assert g["actions"].shape == (EPISODE_LENGTHS[0], 4)
    meta = json.loads(recorded.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == ENV_ID
    assert meta["env_info"]["env_kwargs"]["control_mode"] == CONTROL_MODE
    assert meta["env_info"]["env_kwargs"]["obs_mode"] == "state"
    assert [e["episode_id"] for e in meta["episodes"]] == [0, 1, 2]


def test_load_recorded(recorded):
    assert detect_format(recorded) == "maniskill"
    demos = load_demos(recorded)
    assert demos.env_id == ENV_ID
    assert demos.control_mode == CONTROL_MODE
    assert (demos.obs_dim, demos.act_dim) == (48, 4)
    assert len(demos.episodes) == 3
    assert [len(e.actions) for e in demos.episodes] == list(EPISODE_LENGTHS)
    assert demos.num_transitions == sum(EPISODE_LENGTHS)
    for e in demos.episodes:
        assert e.obs.dtype == np.float32 and e.actions.dtype == np.float32
        assert len(e.obs) == len(e.actions) + 1
    assert demos.source == str(recorded)
    assert len(demos.sha256) == 64
    with h5py.File(recorded) as f:
        np.testing.assert_array_equal(demos.episodes[1].actions, f["traj_1/actions"][()])
        np.testing.assert_array_equal(demos.episodes[1].obs, f["traj_1/obs"][()])


def test_max_episodes_and_hash_is_stable(recorded, copy):
    demos = load_demos(recorded, max_episodes=2)
    assert len(demos.episodes) == 2
    again = load_demos(copy())
    assert again.sha256 == demos.sha256  # same bytes, same hash, wherever the file is


def test_check_task(recorded):
    demos = load_demos(recorded)
    check_task(demos, ENV_ID, CONTROL_MODE)
    with pytest.raises(DatasetError, match="env id 'StackCube-v1'"):
        check_task(demos, "PickCube-v1", CONTROL_MODE)
    with pytest.raises(DatasetError, match="control mode 'pd_ee_delta_pos'"):
        check_task(demos, ENV_ID, "pd_joint_pos")
    with pytest.raises(DatasetError, match="control mode"):
        check_task(demos, ENV_ID, None)


def test_dict_obs_is_refused_with_replay_hint(tmp_path):
    h5 = _record(tmp_path, "dictobs", "state_dict")
    with h5py.File(h5) as f:
        assert isinstance(f["traj_0/obs"], h5py.Group)  # what ManiSkill writes for dict obs
    with pytest.raises(DatasetError, match=r"traj_0/obs.*obs_mode=state") as info:
        load_demos(h5)
    assert str(h5) in str(info.value)


@pytest.mark.parametrize(
    "damage, key",
    [
        (lambda f: f["traj_1"].__delitem__("actions"), "traj_1/actions"),
        (lambda f: f["traj_0"].__delitem__("obs"), "traj_0/obs"),
        (lambda f: f.__delitem__("traj_2"), "traj_2"),
    ],
    ids=["no-actions", "no-obs", "no-group"],
)
def test_missing_keys(copy, damage, key):
    h5 = copy()
    with h5py.File(h5, "a") as f:
        damage(f)
    with pytest.raises(DatasetError, match=key) as info:
        load_demos(h5)
    assert str(h5) in str(info.value)


def _replace(h5: Path, key: str, value) -> None:
    with h5py.File(h5, "a") as f:
        del f[key]
        f[key] = value


def test_obs_not_one_longer_than_actions(copy):
    h5 = copy()
    with h5py.File(h5) as f:
        obs = f["traj_1/obs"][()]
    _replace(h5, "traj_1/obs", obs[:-1])
    with pytest.raises(DatasetError, match=r"traj_1/obs.*expected %d" % (EPISODE_LENGTHS[1] + 1)):
        load_demos(h5)


def test_nan_actions(copy):
    h5 = copy()
    with h5py.File(h5) as f:
        act = f["traj_2/actions"][()]
    act[1, 2] = np.nan
    _replace(h5, "traj_2/actions", act)
    with pytest.raises(DatasetError, match=r"traj_2/actions.*NaN"):
        load_demos(h5)


def test_wrong_rank(copy):
    h5 = copy()
    _replace(h5, "traj_0/actions", np.zeros((EPISODE_LENGTHS[0], 2, 2), np.float32))
    with pytest.raises(DatasetError, match=r"traj_0/actions.*2-D"):
        load_demos(h5)


def test_missing_json(copy):
    h5 = copy()
    h5.with_suffix(".json").unlink()
    with pytest.raises(DatasetError, match=r"demo\.json.*env_info"):
        load_demos(h5)


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d.pop("env_info"), "env_info"),
        (lambda d: d["env_info"].pop("env_id"), "env_info.env_id"),
        (lambda d: d.pop("episodes"), "episodes"),
        (lambda d: d.__setitem__("episodes", []), "episodes"),
        (lambda d: d["episodes"][0].__setitem__("episode_id", 7), "traj_7"),
        (lambda d: d["episodes"][1].__setitem__("control_mode", "pd_joint_pos"), "control_mode"),
    ],
    ids=["no-env-info", "no-env-id", "no-episodes", "empty-episodes", "unknown-traj", "mixed-modes"],
)
def test_bad_json(copy, edit, key):
    h5 = copy()
    _edit_json(h5, edit)
    with pytest.raises(DatasetError, match=key) as info:
        load_maniskill(h5)
    assert "demo." in str(info.value)


def test_json_not_json(copy):
    h5 = copy()
    h5.with_suffix(".json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"demo\.json: not valid JSON"):
        load_demos(h5)


def test_truncated_h5(recorded, tmp_path):
    h5 = tmp_path / "cut.h5"
    data = recorded.read_bytes()
    h5.write_bytes(data[: len(data) // 2])
    shutil.copy(recorded.with_suffix(".json"), h5.with_suffix(".json"))
    with pytest.raises(DatasetError, match=r"cut\.h5: not a readable HDF5"):
        load_demos(h5)
