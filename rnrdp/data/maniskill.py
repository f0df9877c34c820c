"""ManiSkill3 trajectory files: ``NAME.h5`` plus the sibling ``NAME.json``.

The layout is the one ManiSkill's ``RecordEpisode`` wrapper and its
``replay_trajectory`` tool write:

- h5: one group per episode, ``traj_0``, ``traj_1``, ...; each holds ``obs``
  (``T+1`` rows: the reset observation, then one per step), ``actions`` (``T`` rows),
  and other keys (``terminated``, ``truncated``, ``success``, ``env_states/...``, ...).
  With ``obs_mode="state"`` ``obs`` is a 2-D dataset; other observation modes store a
  group of nested datasets.
- json: ``env_info`` (``env_id``, ``env_kwargs`` with ``obs_mode`` and
  ``control_mode``, ``max_episode_steps``) and ``episodes`` (``episode_id``,
  ``control_mode``, ``elapsed_steps``, ``episode_seed``, ``reset_kwargs``, ...).

Camera observation modes (``rgb``, ``rgbd``, ``rgb+depth``) store ``obs`` as a group::

    obs/agent/qpos, obs/agent/qvel, obs/extra/<k>     (T+1, .) the robot's own state
    obs/sensor_data/<cam>/rgb                          (T+1, H, W, 3) uint8
    obs/sensor_data/<cam>/depth                        (T+1, H, W, 1) int16 mm
    obs/sensor_param/<cam>/...                         camera matrices (not read)

They load as ``obs`` = ``agent/*`` then ``extra/*``, each in sorted key order, row by row
(what ManiSkill's visual modes put in ``extra`` is robot state only: object poses are
left out unless the mode has ``state`` in it), and ``images`` ``<cam>_rgb`` /
``<cam>_depth`` (uint16) read lazily.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py

import numpy as np

from .episodes import (
    DatasetError, DemoSet, Episode, check_episodes_agree, open_hdf5, read_frames, sha256_files, validate_array,
)

__all__ = ["json_path_for", "load_maniskill"]


def json_path_for(h5_path: str | Path) -> Path:
    """The json ManiSkill writes beside ``h5_path`` (same name, ``.json``)."""
    return Path(h5_path).with_suffix(".json")


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(
            f"{path}: missing: ManiSkill trajectories need the sibling .json (key 'env_info') "
            "that RecordEpisode writes beside the .h5"
        )
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: top level must be an object with keys 'env_info', 'episodes'")
    return data


def _episode_ids(meta: dict, json_path: Path, h5: h5py.File, h5_path: Path) -> list[int]:
    episodes = meta.get("episodes")
    if not isinstance(episodes, list):
        raise DatasetError(f"{json_path}: key 'episodes' is missing or not a list")
    ids = []
    for i, ep in enumerate(episodes):
        if not isinstance(ep, dict) or not isinstance(ep.get("episode_id"), int):
            raise DatasetError(f"{json_path}: key 'episodes[{i}].episode_id' is missing or not an int")
        ids.append(ep["episode_id"])
    if not ids:
        raise DatasetError(f"{json_path}: key 'episodes' is empty: the file holds no demonstrations")
    for eid in ids:
        if f"traj_{eid}" not in h5:
            raise DatasetError(f"{h5_path}: key 'traj_{eid}' is missing (listed in {json_path.name})")
    return ids


def _control_mode(meta: dict, json_path: Path) -> str:
    env_kwargs = meta["env_info"].get("env_kwargs") or {}
    modes = {ep.get("control_mode") for ep in meta["episodes"] if isinstance(ep, dict)}
    modes.discard(None)
    if len(modes) > 1:
        raise DatasetError(
            f"{json_path}: key 'episodes[].control_mode' mixes control modes {sorted(modes)}"
        )
    kw_mode = env_kwargs.get("control_mode")
    ep_mode = next(iter(modes), None)
    if kw_mode is not None and ep_mode is not None and kw_mode != ep_mode:
        raise DatasetError(
            f"{json_path}: key 'env_info.env_kwargs.control_mode' is {kw_mode!r} but the "
            f"episodes say {ep_mode!r}"
        )
    mode = kw_mode or ep_mode
    if not isinstance(mode, str):
        raise DatasetError(
            f"{json_path}: key 'env_info.env_kwargs.control_mode' is missing (and no episode "
            "records 'control_mode')"
        )
    return mode


def load_maniskill(path: str | Path, *, max_episodes: int | None = None) -> DemoSet:
    """Load a ManiSkill3 ``.h5`` (state observations) and its sibling ``.json``."""
    h5_path = Path(path)
    json_path = json_path_for(h5_path)
    meta = _read_json(json_path)
    env_info = meta.get("env_info")
    if not isinstance(env_info, dict):
        raise DatasetError(f"{json_path}: key 'env_info' is missing or not an object")
    env_id = env_info.get("env_id")
    if not isinstance(env_id, str) or not env_id:
        raise DatasetError(f"{json_path}: key 'env_info.env_id' is missing or not a string")
    if not isinstance(meta.get("episodes"), list):
        raise DatasetError(f"{json_path}: key 'episodes' is missing or not a list")
    control_mode = _control_mode(meta, json_path)
    obs_mode = (env_info.get("env_kwargs") or {}).get("obs_mode")

    with open_hdf5(h5_path) as h5:
        ids = _episode_ids(meta, json_path, h5, h5_path)
        if max_episodes is not None:
            ids = ids[: max(0, max_episodes)]
        episodes = []
        for eid in ids:
            key = f"traj_{eid}"
            group = h5[key]
            if not isinstance(group, h5py.Group):
                raise DatasetError(f"{h5_path}: key {key!r} is not a group")
            if "actions" not in group:
                raise DatasetError(f"{h5_path}: key '{key}/actions' is missing")
            if "obs" not in group:
                raise DatasetError(
                    f"{h5_path}: key '{key}/obs' is missing (obs_mode={obs_mode!r}): state "
                    "observations are required; replay the trajectories with obs_mode=state "
                    "(python -m mani_skill.trajectory.replay_trajectory --traj-path ... -o state "
                    "--save-traj)"
                )
            if isinstance(group["obs"], h5py.Group) and "sensor_data" not in group["obs"]:
                raise DatasetError(
                    f"{h5_path}: key '{key}/obs' is a group (obs_mode={obs_mode!r}) with neither a 2-D "
                    "state array nor 'sensor_data' camera frames: replay the trajectories with "
                    "obs_mode=state or rgb / rgbd (python -m mani_skill.trajectory.replay_trajectory "
                    "--traj-path ... -o state --save-traj)"
                )
            if isinstance(group["actions"], h5py.Group):
                raise DatasetError(
                    f"{h5_path}: key '{key}/actions' is a group (dict action space); a flat "
                    "action array is required"
                )
            actions = validate_array(group["actions"], file=h5_path, key=f"{key}/actions")
            rows = len(actions) + 1
            if isinstance(group["obs"], h5py.Group):
                obs, images = _read_camera_obs(h5_path, group["obs"], f"{key}/obs", rows)
            else:
                obs = validate_array(group["obs"], file=h5_path, key=f"{key}/obs", rows=rows)
                images = {}
            episodes.append(Episode(obs=obs, actions=actions, images=images))
    if not episodes:
        raise DatasetError(f"{h5_path}: key 'traj_*': no episodes to load (max_episodes={max_episodes})")
    check_episodes_agree(episodes, h5_path, "traj_*/obs")
    return DemoSet(
        episodes=tuple(episodes),
        env_id=env_id,
        control_mode=control_mode,
        source=str(h5_path),
        sha256=sha256_files([h5_path, json_path]),
    )


# ManiSkill's camera streams (it writes depth as int16 mm; it is read as uint16).
_STREAMS = ("rgb", "depth")


def _read_camera_obs(h5_path: Path, obs: h5py.Group, where: str, rows: int):
    """``(state (rows, C) float32, {image key: HDF5Frames})`` of a camera-mode ``obs`` group."""
    parts = []
    for top in ("agent", "extra"):
        if top not in obs:
            if top == "agent":
                raise DatasetError(f"{h5_path}: key '{where}/agent' is missing: the robot state (qpos, qvel) is required")
            continue
        group = obs[top]
        for name in sorted(group.keys()):
            member = group[name]
            if isinstance(member, h5py.Group):
                raise DatasetError(f"{h5_path}: key '{where}/{top}/{name}' is a group; only arrays are read as state")
            arr = member[()]
            parts.append(validate_array(arr.reshape(len(arr), -1) if arr.ndim > 1 else arr,
                                        file=h5_path, key=f"{where}/{top}/{name}", rows=rows))
    state = np.ascontiguousarray(np.concatenate(parts, axis=1))
    images = {}
    sensors = obs["sensor_data"]
    for cam in sorted(sensors.keys()):
        cam_group = sensors[cam]
        if not isinstance(cam_group, h5py.Group):
            raise DatasetError(f"{h5_path}: key '{where}/sensor_data/{cam}' is not a group of camera streams")
        for stream, member in cam_group.items():
            key = f"{where}/sensor_data/{cam}/{stream}"
            if stream not in _STREAMS:
                raise DatasetError(f"{h5_path}: key {key!r} is not a camera stream rnrdp reads (rgb, depth)")
            images[f"{cam}_{stream}"] = read_frames(h5_path, member, key, stream, rows, any_int=stream == "depth")
    if not images:
        raise DatasetError(f"{h5_path}: key '{where}/sensor_data' holds no camera streams")
    return state, images
