"""The in-memory form every demonstration loader produces.

An :class:`Episode` is one demonstration: a float32 observation array and a float32
action array.  ManiSkill and Minari store one observation more than actions (the
observation after the last action); D4RL's flat files store as many as actions.
A :class:`DemoSet` is the episodes of one file plus what the file says about the
task it was recorded on, so training can refuse demos for another task.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import h5py
import numpy as np

from rnrdp.data.frames import IMAGE_DTYPES, FrameSeq, HDF5Frames

__all__ = [
    "DatasetError", "Episode", "DemoSet", "check_task", "check_episodes_agree", "open_hdf5", "read_frames",
    "sha256_files", "validate_array",
]


class DatasetError(ValueError):
    """A demonstration file is missing, unreadable or malformed.

    The message always names the file and the key that is missing or malformed.
    """


@dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration.

    obs: ``(T+1, C_o)`` (ManiSkill, Minari) or ``(T, C_o)`` (D4RL flat) float32 state.
    actions: ``(T, C_a)`` float32.
    images: camera streams by key (``<camera>_rgb`` / ``<camera>_depth``), each
        ``(len(obs), H, W, C)`` and read lazily (:mod:`rnrdp.data.frames`); empty for
        state-only demos.
    """

    obs: np.ndarray
    actions: np.ndarray
    images: Mapping[str, FrameSeq] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("obs", "actions"):
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.dtype != np.float32:
                raise ValueError(
                    f"Episode.{name} must be a 2-D float32 array, got "
                    f"{type(arr).__name__} {getattr(arr, 'shape', None)} {getattr(arr, 'dtype', None)}"
                )
        t_o, t_a = len(self.obs), len(self.actions)
        if t_a < 1 or t_o not in (t_a, t_a + 1):
            raise ValueError(
                f"Episode needs >= 1 action and len(obs) in (T, T+1); got {t_o} obs, {t_a} actions"
            )
        for key, frames in self.images.items():
            frames.check(key, t_o)

    def __len__(self) -> int:
        """Number of actions (transitions)."""
        return len(self.actions)


@dataclass(frozen=True, eq=False)
class DemoSet:
    """The episodes of one demonstration file and the task it was recorded on."""

    episodes: tuple[Episode, ...]
    env_id: str | None
    control_mode: str | None
    source: str
    sha256: str

    def __post_init__(self) -> None:
        if not self.episodes:
            raise ValueError("DemoSet needs at least one episode")
        dims = {(e.obs.shape[1], e.actions.shape[1]) for e in self.episodes}
        if len(dims) != 1:
            raise ValueError(f"episodes disagree on (obs_dim, act_dim): {sorted(dims)}")
        cams = {tuple(sorted((k, v.shape[1:], str(v.dtype)) for k, v in e.images.items())) for e in self.episodes}
        if len(cams) != 1:
            raise ValueError(f"episodes disagree on their image keys / shapes: {sorted(cams)}")

    @property
    def image_keys(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """``{key: ((H, W, C), dtype name)}`` of the camera streams (empty: state only)."""
        return {k: (tuple(v.shape[1:]), str(v.dtype)) for k, v in sorted(self.episodes[0].images.items())}

    @property
    def obs_dim(self) -> int:
        return int(self.episodes[0].obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.episodes[0].actions.shape[1])

    @property
    def num_transitions(self) -> int:
        return sum(len(e.actions) for e in self.episodes)

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return (
            f"DemoSet({len(self.episodes)} episodes, {self.num_transitions} transitions, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim}, env_id={self.env_id!r}, "
            f"control_mode={self.control_mode!r}, source={self.source!r}, sha256={self.sha256[:12]}...)"
        )


def check_task(demoset: DemoSet, env_id: str | None, control_mode: str | None) -> None:
    """Refuse demonstrations recorded on another task or under another controller.

    A file that records its task (ManiSkill's json, Minari's env spec) must match it
    exactly: ``env_id`` equal, and ``control_mode`` equal, where ``None`` means absolute
    joint positions (Adroit) and so differs from any named controller.  D4RL flat files
    record neither; nothing is held against them.
    """
    recorded = demoset.env_id is not None or demoset.control_mode is not None
    if not recorded:
        return
    problems = []
    if demoset.env_id != env_id:
        problems.append(f"env id {demoset.env_id!r} (task wants {env_id!r})")
    if demoset.control_mode != control_mode:
        problems.append(f"control mode {demoset.control_mode!r} (task wants {control_mode!r})")
    if problems:
        raise DatasetError(
            f"{demoset.source}: demonstrations do not match the task: recorded "
            + "; ".join(problems)
        )


def sha256_files(paths: Iterable[str | Path]) -> str:
    """One SHA-256 over the bytes of ``paths``, in the order given."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def validate_array(data, *, file: str | Path, key: str, rows: int | None = None) -> np.ndarray:
    """Read ``data`` (an h5py dataset or array) as a finite 2-D float32 array.

    Raises DatasetError naming ``file`` and ``key`` when it is not numeric, not 2-D
    (a 1-D array of scalars becomes one column), has ``rows`` != its length, or holds
    NaN/inf.
    """
    try:
        arr = np.asarray(data[()])
    except Exception as exc:  # h5py raises OSError and friends on a damaged dataset
        raise DatasetError(f"{file}: key {key!r} cannot be read: {exc}") from exc
    if arr.dtype.kind not in "fiub":
        raise DatasetError(f"{file}: key {key!r} is not numeric (dtype {arr.dtype})")
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise DatasetError(f"{file}: key {key!r} must be 2-D (steps, dim), got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise DatasetError(f"{file}: key {key!r} is empty (shape {arr.shape})")
    if rows is not None and arr.shape[0] != rows:
        raise DatasetError(f"{file}: key {key!r} has {arr.shape[0]} rows, expected {rows}")
    arr = arr.astype(np.float32, copy=False)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DatasetError(
            f"{file}: key {key!r} holds NaN/inf values (first at row {bad[0]}, column {bad[1]})"
        )
    return np.ascontiguousarray(arr)


@contextmanager
def open_hdf5(path: str | Path) -> Iterator[h5py.File]:
    """Open ``path`` read-only; HDF5 errors inside the block become DatasetError.

    A file that is not HDF5, or is truncated, fails at open; damage further in
    (a corrupt object header, a missing chunk) surfaces as OSError/KeyError/RuntimeError
    when a key is read, and is reported with the file's name.
    """
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file: {exc}") from exc
    try:
        with h5:
            yield h5
    except DatasetError:
        raise
    except (OSError, KeyError, RuntimeError) as exc:
        raise DatasetError(f"{path}: damaged HDF5 file, a key cannot be read: {exc}") from exc


def read_frames(file: str | Path, member, key: str, kind: str, rows: int, *, any_int: bool = False) -> HDF5Frames:
    """A camera stream ``member`` of ``file`` as lazy frames of image kind ``kind`` (``rgb`` /
    ``depth``): a ``(rows, H, W, C)`` dataset in that kind's dtype, or with ``any_int`` any
    integer dtype (cast per read).  DatasetError naming ``file`` and ``key`` otherwise."""
    channels, want = (3 if kind == "rgb" else 1), IMAGE_DTYPES[kind]
    ok_dtype = isinstance(member, h5py.Dataset) and (member.dtype == want or (any_int and member.dtype.kind in "iu"))
    if not ok_dtype or member.ndim != 4 or member.shape[-1] != channels:
        got = f"{member.shape} {member.dtype}" if isinstance(member, h5py.Dataset) else "a group"
        raise DatasetError(f"{file}: key {key!r} must be (T+1, H, W, {channels}) {want}, got {got}")
    if member.shape[0] != rows:
        raise DatasetError(f"{file}: key {key!r} has {member.shape[0]} frames, expected {rows} (one per observation)")
    return HDF5Frames.of(file, member, want)


def check_episodes_agree(episodes: Iterable[Episode], file: str | Path, what: str) -> None:
    """DatasetError naming ``file`` and the ``what`` keys (e.g. ``'episode_*/observations'``)
    unless every episode has the same obs / action dims and the same camera streams."""
    episodes = list(episodes)
    dims = {(e.obs.shape[1], e.actions.shape[1]) for e in episodes}
    if len(dims) != 1:
        raise DatasetError(f"{file}: key '{what}|actions' dims differ between episodes: {sorted(dims)}")
    cams = {tuple(sorted((k, v.shape[1:]) for k, v in e.images.items())) for e in episodes}
    if len(cams) != 1:
        raise DatasetError(f"{file}: key '{what}' camera keys or frame shapes differ between episodes: {sorted(cams)}")
