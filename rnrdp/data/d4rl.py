"""D4RL-style flat HDF5 files: all steps of all episodes concatenated.

Top-level datasets ``observations`` (N, C_o) and ``actions`` (N, C_a), one
observation per action; episode ends are the rows where ``terminals`` or
``timeouts`` is true (an episode ends *after* that row).  Rows after the last end
form a final episode.  Without either key the whole file is one episode.  The format
records no env id or control mode.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from .episodes import DatasetError, DemoSet, Episode, open_hdf5, sha256_files, validate_array

__all__ = ["is_d4rl_file", "load_d4rl"]

_BOUNDARY_KEYS = ("terminals", "timeouts")


def is_d4rl_file(h5: h5py.File) -> bool:
    """Top-level ``observations`` or ``actions``: D4RL (the loader names a missing one)."""
    return "observations" in h5 or "actions" in h5


def _flags(h5: h5py.File, key: str, n: int, h5_path: Path) -> np.ndarray | None:
    if key not in h5:
        return None
    ds = h5[key]
    if not isinstance(ds, h5py.Dataset):
        raise DatasetError(f"{h5_path}: key {key!r} is not a dataset")
    try:
        arr = np.asarray(ds[()])
    except Exception as exc:
        raise DatasetError(f"{h5_path}: key {key!r} cannot be read: {exc}") from exc
    arr = arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr
    if arr.ndim != 1 or len(arr) != n:
        raise DatasetError(f"{h5_path}: key {key!r} has shape {arr.shape}, expected ({n},)")
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{h5_path}: key {key!r} is not boolean/numeric (dtype {arr.dtype})")
    return arr.astype(bool)


def load_d4rl(path: str | Path, *, max_episodes: int | None = None) -> DemoSet:
    h5_path = Path(path)
    with open_hdf5(h5_path) as h5:
        for key in ("observations", "actions"):
            if key not in h5:
                raise DatasetError(f"{h5_path}: key {key!r} is missing")
            if not isinstance(h5[key], h5py.Dataset):
                raise DatasetError(f"{h5_path}: key {key!r} is a group; a flat (N, dim) array is required")
        actions = validate_array(h5["actions"], file=h5_path, key="actions")
        n = len(actions)
        obs = validate_array(h5["observations"], file=h5_path, key="observations", rows=n)
        ends = np.zeros(n, dtype=bool)
        for key in _BOUNDARY_KEYS:
            flags = _flags(h5, key, n, h5_path)
            if flags is not None:
                ends |= flags
    stops = (np.flatnonzero(ends) + 1).tolist()
    if not stops or stops[-1] != n:
        stops.append(n)
    episodes = []
    start = 0
    for stop in stops:
        if max_episodes is not None and len(episodes) >= max_episodes:
            break
        episodes.append(Episode(obs=obs[start:stop].copy(), actions=actions[start:stop].copy()))
        start = stop
    if not episodes:
        raise DatasetError(f"{h5_path}: key 'actions': no episodes to load (max_episodes={max_episodes})")
    return DemoSet(
        episodes=tuple(episodes),
        env_id=None,
        control_mode=None,
        source=str(h5_path),
        sha256=sha256_files([h5_path]),
    )
