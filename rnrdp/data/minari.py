"""Minari datasets (e.g. ``D4RL/relocate/human-v2``), read with h5py alone.

What minari 0.5.4's HDF5 storage writes for a dataset ``NS/NAME-vK`` under
``$MINARI_DATASETS_PATH``::

    NS/NAME-vK/data/main_data.hdf5   groups episode_0, episode_1, ... each with
                                     observations (T+1, C_o), actions (T, C_a),
                                     rewards, terminations, truncations (T,),
                                     optional infos/; attrs id, seed, total_steps
    NS/NAME-vK/data/metadata.json    dataset metadata; "env_spec" is the env's
                                     gymnasium EnvSpec as a JSON *string*
                                     ("eval_env_spec" likewise)

Minari before 0.5 kept the same metadata as attributes on ``main_data.hdf5``; both
places are read.

Dict observation spaces are stored as groups.  The one kind read is a visual demo's
(what ``rnrdp-demos adroit --obs rgb|rgbd`` writes)::

    episode_k/observations/state          (T+1, C_s)     the state vector
    episode_k/observations/<cam>_rgb      (T+1, H, W, 3) uint8
    episode_k/observations/<cam>_depth    (T+1, H, W, 1) uint16 millimetres

The state is read at load time; the frames become :class:`~rnrdp.data.frames.HDF5Frames`
that read rows only when asked.  Any other member of the group (tuple spaces, nested
dicts, unknown keys) is refused naming the file and key.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py

from .episodes import (
    DatasetError, DemoSet, Episode, check_episodes_agree, open_hdf5, read_frames, sha256_files, validate_array,
)
from .frames import image_kind

__all__ = ["MAIN_DATA", "METADATA", "resolve_minari_path", "is_minari_dir", "find_minari_datasets", "minari_env_id", "load_minari"]

MAIN_DATA = "main_data.hdf5"
METADATA = "metadata.json"
_EPISODE_RE = re.compile(r"^episode_(\d+)$")


def resolve_minari_path(path: str | Path) -> Path | None:
    """The ``main_data.hdf5`` a dataset directory (or its ``data/``) holds, else None."""
    p = Path(path)
    for cand in (p / "data" / MAIN_DATA, p / MAIN_DATA):
        if cand.is_file():
            return cand
    return None


def is_minari_dir(path: str | Path) -> bool:
    return Path(path).is_dir() and resolve_minari_path(path) is not None


def find_minari_datasets(root: str | Path, max_depth: int = 4) -> list[Path]:
    """The Minari dataset directories below ``root`` (a ``$MINARI_DATASETS_PATH``-style
    root holds ``NS/NAME-vK/data/main_data.hdf5``), sorted; at most ``max_depth`` levels
    down, without looking inside a dataset."""
    found: list[Path] = []

    def walk(d: Path, depth: int) -> None:
        try:
            subs = sorted(c for c in d.iterdir() if c.is_dir() and not c.name.startswith("."))
        except OSError:
            return
        for c in subs:
            if is_minari_dir(c):
                found.append(c)
            elif depth < max_depth:
                walk(c, depth + 1)

    walk(Path(root), 1)
    return found


def minari_env_id(dataset: str | Path) -> str | None:
    """The env id a Minari dataset directory records (None when it records none)."""
    h5_path = resolve_minari_path(dataset)
    if h5_path is None:
        return None
    with open_hdf5(h5_path) as h5:
        return _read_env_id(h5_path, h5)[0]


def _env_id_from_spec(spec, where: str) -> str | None:
    if spec is None:
        return None
    if isinstance(spec, bytes):
        spec = spec.decode()
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{where}: key 'env_spec' is not valid JSON: {exc}") from exc
    if spec is None:
        return None
    if not isinstance(spec, dict) or not isinstance(spec.get("id"), str):
        raise DatasetError(f"{where}: key 'env_spec.id' is missing or not a string")
    return spec["id"]


def _read_env_id(h5_path: Path, h5: h5py.File) -> tuple[str | None, Path | None]:
    """Env id from metadata.json beside the hdf5 (minari >= 0.5) or from file attrs."""
    meta_path = h5_path.parent / METADATA
    if meta_path.is_file():
        try:
            with open(meta_path) as f:
                meta = json.load(f)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{meta_path}: not valid JSON: {exc}") from exc
        if not isinstance(meta, dict):
            raise DatasetError(f"{meta_path}: top level must be an object with key 'env_spec'")
        env_id = _env_id_from_spec(meta.get("env_spec"), str(meta_path))
        if env_id is None:
            env_id = _env_id_from_spec(meta.get("eval_env_spec"), str(meta_path))
        return env_id, meta_path
    env_id = _env_id_from_spec(h5.attrs.get("env_spec"), str(h5_path))
    if env_id is None:
        env_id = _env_id_from_spec(h5.attrs.get("eval_env_spec"), str(h5_path))
    return env_id, None


def load_minari(path: str | Path, *, max_episodes: int | None = None) -> DemoSet:
    """Load a Minari dataset: its directory, its ``data/`` directory or ``main_data.hdf5``."""
    p = Path(path)
    if p.is_dir():
        h5_path = resolve_minari_path(p)
        if h5_path is None:
            raise DatasetError(f"{p}: key 'data/{MAIN_DATA}' is missing: not a Minari dataset directory")
    else:
        h5_path = p
    with open_hdf5(h5_path) as h5:
        env_id, meta_path = _read_env_id(h5_path, h5)
        numbered = []
        for key in h5.keys():
            m = _EPISODE_RE.match(key)
            if m:
                numbered.append((int(m.group(1)), key))
        if not numbered:
            raise DatasetError(f"{h5_path}: key 'episode_0' is missing: the file holds no episodes")
        numbered.sort()
        if max_episodes is not None:
            numbered = numbered[: max(0, max_episodes)]
        episodes = []
        for _, key in numbered:
            group = h5[key]
            if not isinstance(group, h5py.Group):
                raise DatasetError(f"{h5_path}: key {key!r} is not a group")
            for sub in ("observations", "actions"):
                if sub not in group:
                    raise DatasetError(f"{h5_path}: key '{key}/{sub}' is missing")
            if isinstance(group["actions"], h5py.Group):
                raise DatasetError(f"{h5_path}: key '{key}/actions' is a group (dict/tuple space); a flat Box array is required")
            actions = validate_array(group["actions"], file=h5_path, key=f"{key}/actions")
            rows = len(actions) + 1
            if isinstance(group["observations"], h5py.Group):
                obs, images = _read_dict_obs(h5_path, group["observations"], f"{key}/observations", rows)
            else:
                obs = validate_array(group["observations"], file=h5_path, key=f"{key}/observations", rows=rows)
                images = {}
            episodes.append(Episode(obs=obs, actions=actions, images=images))
    if not episodes:
        raise DatasetError(f"{h5_path}: key 'episode_*': no episodes to load (max_episodes={max_episodes})")
    check_episodes_agree(episodes, h5_path, "episode_*/observations")
    files = [h5_path] + ([meta_path] if meta_path is not None else [])
    return DemoSet(
        episodes=tuple(episodes),
        env_id=env_id,
        control_mode=None,
        source=str(h5_path),
        sha256=sha256_files(files),
    )


def _read_dict_obs(h5_path: Path, obs: h5py.Group, where: str, rows: int):
    """``(state (rows, C_s) float32, {image key: HDF5Frames})`` of a visual demo's
    observation group; DatasetError naming the file and key for anything else in it."""
    if "state" not in obs:
        raise DatasetError(
            f"{h5_path}: key '{where}/state' is missing: a dict observation group needs a 'state' array "
            f"beside its '<camera>_rgb' / '<camera>_depth' frames (it has: {', '.join(obs.keys()) or 'nothing'})"
        )
    if isinstance(obs["state"], h5py.Group):
        raise DatasetError(f"{h5_path}: key '{where}/state' is a group; a (T+1, C) array is required")
    state = validate_array(obs["state"], file=h5_path, key=f"{where}/state", rows=rows)
    images = {}
    for name, member in obs.items():
        if name == "state":
            continue
        key = f"{where}/{name}"
        try:
            kind = image_kind(name)
        except ValueError:
            raise DatasetError(
                f"{h5_path}: key {key!r} is not 'state' nor a camera stream '<camera>_rgb' / '<camera>_depth'"
            ) from None
        images[name] = read_frames(h5_path, member, key, kind, rows)
    return state, images
