"""Demonstration loaders: ManiSkill3 trajectories, Minari datasets, D4RL flat HDF5,
LeRobot datasets.

``load_demos(path)`` looks at what the path holds and picks the loader:

- a directory holding ``meta/info.json``: a LeRobot dataset (:mod:`rnrdp.data.lerobot`);
- a directory holding ``data/main_data.hdf5`` (or ``main_data.hdf5``): Minari;
- an HDF5 file whose top-level groups are ``traj_N`` (or that has a ManiSkill
  ``.json`` beside it): ManiSkill, with the sibling ``.json``;
- an HDF5 file whose top-level groups are ``episode_N``: Minari;
- an HDF5 file with top-level ``observations`` and ``actions``: D4RL flat.

Anything else raises :class:`DatasetError` naming the file and the key it lacks.
``find_dataset(path, env_id)`` first turns a Minari datasets root (what ``rnrdp-demos
adroit --out DIR`` writes: ``DIR/rnrdp/<task>/<expert>-v0/``) into the one dataset below it.
"""

from __future__ import annotations

from pathlib import Path

from .d4rl import is_d4rl_file, load_d4rl
from .episodes import DatasetError, DemoSet, Episode, check_task, open_hdf5
from .lerobot import INFO as LEROBOT_INFO
from .lerobot import is_lerobot_dir, load_lerobot
from .maniskill import json_path_for, load_maniskill
from .minari import MAIN_DATA, find_minari_datasets, is_minari_dir, load_minari, minari_env_id

__all__ = [
    "DatasetError",
    "DemoSet",
    "Episode",
    "check_task",
    "detect_format",
    "find_dataset",
    "load_demos",
    "load_d4rl",
    "load_lerobot",
    "load_maniskill",
    "load_minari",
]


def detect_format(path: str | Path) -> str:
    """``"maniskill"``, ``"minari"``, ``"d4rl"`` or ``"lerobot"`` for what ``path`` holds; else
    DatasetError."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or directory")
    if p.is_dir():
        if is_lerobot_dir(p):
            return "lerobot"
        if is_minari_dir(p):
            return "minari"
        if (p / "meta").is_dir():
            raise DatasetError(f"{p / LEROBOT_INFO}: missing: a LeRobot dataset folder needs meta/info.json "
                               "(codebase_version, fps, features)")
        raise DatasetError(
            f"{p}: key 'data/{MAIN_DATA}' is missing: a directory must be a Minari dataset (or a LeRobot "
            f"dataset, with '{LEROBOT_INFO}'); pass a ManiSkill .h5 or a D4RL .hdf5 file directly"
        )
    with open_hdf5(p) as h5:
        keys = list(h5.keys())
        if any(k.startswith("traj_") for k in keys):
            return "maniskill"
        if any(k.startswith("episode_") for k in keys):
            return "minari"
        if is_d4rl_file(h5):
            return "d4rl"
    if json_path_for(p).is_file():
        return "maniskill"  # e.g. a ManiSkill file with no episodes: its loader says so
    if p.name == MAIN_DATA:
        return "minari"
    shown = ", ".join(keys[:8]) or "none"
    raise DatasetError(
        f"{p}: key 'traj_0' / 'episode_0' / 'observations' is missing: not a ManiSkill, "
        f"Minari or D4RL file (top-level keys: {shown})"
    )


def find_dataset(path: str | Path, env_id: str | None = None) -> tuple[Path, str | None]:
    """``(what to load, why)`` for ``path``: ``path`` itself (why None) unless it is a
    directory that is not a dataset but a Minari datasets root.  Then the one dataset below
    it, or the one recording ``env_id`` among several; ``why`` says which rule picked it.
    Several candidates (or none) raise :class:`DatasetError` naming them."""
    p = Path(path)
    if not p.is_dir() or is_minari_dir(p) or is_lerobot_dir(p):
        return p, None
    found = find_minari_datasets(p)
    if not found:
        return p, None  # detect_format says what a directory must hold
    if len(found) == 1:
        return found[0], f"the only Minari dataset under {p}"
    names = ", ".join(str(d.relative_to(p)) for d in found)
    if env_id is not None:
        fitting = [d for d in found if minari_env_id(d) == env_id]
        if len(fitting) == 1:
            return fitting[0], f"the only Minari dataset for {env_id} under {p}"
        if fitting:
            names = ", ".join(str(d.relative_to(p)) for d in fitting)
            raise DatasetError(f"{p} holds {len(fitting)} Minari datasets for {env_id}: {names}; pass one of them")
        raise DatasetError(f"{p} holds {len(found)} Minari datasets, none for {env_id}: {names}; pass one of them")
    raise DatasetError(f"{p} holds {len(found)} Minari datasets: {names}; pass one of them")


_LOADERS = {"maniskill": load_maniskill, "minari": load_minari, "d4rl": load_d4rl, "lerobot": load_lerobot}


def load_demos(path: str | Path, *, max_episodes: int | None = None) -> DemoSet:
    """Load the demonstrations at ``path`` (format detected from the content)."""
    if max_episodes is not None and max_episodes < 1:
        raise ValueError(f"max_episodes must be >= 1 or None, got {max_episodes}")
    return _LOADERS[detect_format(path)](path, max_episodes=max_episodes)
