"""LeRobot datasets (codebase v3.0, and v2.1 / v2.0), read from a local folder with pyarrow
and PyAV; nothing is downloaded.

What is read of a dataset folder ``DIR``::

    DIR/meta/info.json     codebase_version, fps, chunks_size, data_path / video_path
                           templates, features {name: {dtype, shape, names, info}}
    DIR/meta/stats.json    {feature: {min, max, mean, std, count, ...}}: kept in provenance
    DIR/meta/episodes/chunk-XXX/file-XXX.parquet   (v3.0) one row per episode: length,
                           data/chunk_index, data/file_index, videos/<key>/chunk_index,
                           videos/<key>/file_index, videos/<key>/from_timestamp, ...
    DIR/meta/episodes.jsonl                        (v2.x) {"episode_index", "length"} lines
    DIR/data/...parquet    one row per frame: observation.state, action, episode_index,
                           frame_index, index, timestamp, task_index (v3.0: many episodes per
                           file; v2.x: one file per episode)
    DIR/videos/...mp4      one stream per camera feature (dtype "video"); v3.0 files hold
                           many episodes back to back, each between its from/to timestamps
    DIR/meta/rnrdp.json    optional, what ``rnrdp-demos export-lerobot`` writes: the env id
                           and control mode the demos were recorded with

Each frame holds an observation and the action taken from it, so an episode loads as ``T``
observations and ``T`` actions (like D4RL's flat files).  ``obs`` is ``observation.state``,
followed by ``observation.environment_state`` when the dataset has one.  Camera features
(``observation.images.<cam>``, or ``observation.image``) become image streams ``<cam>_rgb``
(``image_rgb``) of ``(T, H, W, 3)`` uint8 frames, decoded from the video one episode at a
time on first read and kept in a bounded cache (``RNRDP_VIDEO_CACHE_MB``, default 2048).
Depth-map videos and ``image``-dtype (PNG in parquet) features are not read.
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .episodes import DatasetError, DemoSet, Episode, check_episodes_agree, sha256_files, validate_array
from .frames import FrameSeq

__all__ = ["INFO", "SUPPORTED_VERSIONS", "LeRobotDemoSet", "VideoFrames", "is_lerobot_dir", "load_lerobot",
           "image_key_for"]

INFO = "meta/info.json"
STATS = "meta/stats.json"
RNRDP_META = "meta/rnrdp.json"
SUPPORTED_VERSIONS = ("v3.0", "v2.1", "v2.0")
STATE, ENV_STATE, ACTION = "observation.state", "observation.environment_state", "action"
_V3_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index")


def is_lerobot_dir(path: str | Path) -> bool:
    """A folder holding ``meta/info.json`` is a LeRobot dataset."""
    return Path(path).is_dir() and (Path(path) / INFO).is_file()


def image_key_for(feature: str) -> str:
    """``observation.images.top`` -> ``top_rgb``; ``observation.image`` -> ``image_rgb``."""
    name = feature
    for prefix in ("observation.images.", "observation."):
        if name.startswith(prefix):
            name = name[len(prefix):]
            break
    return name.replace(".", "_").replace("/", "_") + "_rgb"


@dataclass(frozen=True, eq=False, repr=False)
class LeRobotDemoSet(DemoSet):
    """A :class:`DemoSet` that also carries what the dataset's metadata says."""

    fps: float | None = None
    codebase_version: str | None = None
    stats: Mapping[str, Any] = field(default_factory=dict)  # stats.json of the features read
    features: Mapping[str, str] = field(default_factory=dict)  # rnrdp name -> LeRobot feature

    @property
    def provenance(self) -> dict[str, Any]:
        """What a checkpoint trained on these demos should record about them."""
        return {"data_format": "lerobot", "lerobot_codebase_version": self.codebase_version,
                "lerobot_fps": self.fps, "lerobot_features": dict(self.features), "lerobot_stats": dict(self.stats)}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def _read_json(path: Path, what: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing: a LeRobot dataset needs {what}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON: {_first_line(exc)}") from exc


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DatasetError(f"{path}: missing (the dataset's metadata points at it)")
    try:
        pf = pq.ParquetFile(path)
        have = set(pf.schema_arrow.names)
        if columns is not None:
            missing = [c for c in columns if c not in have]
            if missing:
                raise DatasetError(f"{path}: column {missing[0]!r} is missing (columns: {', '.join(sorted(have))})")
        return pf.read(columns=columns)
    except DatasetError:
        raise
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{path}: not a readable parquet file (truncated or damaged): {_first_line(exc)}") from exc


# ---------------------------------------------------------------------------------------
# info.json


@dataclass
class _Info:
    root: Path
    path: Path
    version: str
    fps: float
    chunks_size: int
    data_path: str
    video_path: str | None
    features: dict

    def vector(self, name: str, required: bool) -> int | None:
        """The width of 1-D float feature ``name`` (None when absent and not required)."""
        ft = self.features.get(name)
        if ft is None:
            if required:
                shown = ", ".join(sorted(self.features)) or "none"
                raise DatasetError(f"{self.path}: feature {name!r} is missing (features: {shown})")
            return None
        shape = ft.get("shape") if isinstance(ft, dict) else None
        if not isinstance(shape, list) or len(shape) != 1 or not isinstance(shape[0], int) or shape[0] < 1:
            raise DatasetError(f"{self.path}: feature {name!r} has shape {shape}; rnrdp reads a 1-D vector (shape [n])")
        if ft.get("dtype") in ("video", "image", "string"):
            raise DatasetError(f"{self.path}: feature {name!r} has dtype {ft.get('dtype')!r}; a numeric vector is required")
        return shape[0]

    def cameras(self) -> dict[str, tuple[int, int]]:
        """``{feature: (H, W)}`` of the RGB video features (depth-map videos left out)."""
        out = {}
        for name, ft in sorted(self.features.items()):
            if not isinstance(ft, dict) or ft.get("dtype") != "video":
                continue
            info = ft.get("info") or ft.get("video_info") or {}
            if info.get("is_depth_map") or info.get("video.is_depth_map"):
                continue
            out[name] = self._hw(name, ft)
        keys = [image_key_for(n) for n in out]
        clash = next((k for k in keys if keys.count(k) > 1), None)
        if clash is not None:
            both = [n for n in out if image_key_for(n) == clash]
            raise DatasetError(f"{self.path}: features {both} would both be camera stream {clash!r}; rename one")
        if out and not self.video_path:
            raise DatasetError(f"{self.path}: field 'video_path' is missing but features {sorted(out)} are videos")
        return out

    def _hw(self, name: str, ft: dict) -> tuple[int, int]:
        shape, names = ft.get("shape"), ft.get("names")
        if not isinstance(shape, list) or len(shape) != 3 or not all(isinstance(s, int) and s > 0 for s in shape):
            raise DatasetError(f"{self.path}: feature {name!r} has shape {shape}; a video needs [height, width, 3]")
        order = [str(n).lower() for n in names] if isinstance(names, list) and len(names) == 3 else []
        if order and {"height", "width"} <= set(order):
            c = next((i for i, n in enumerate(order) if n not in ("height", "width")), 2)
            dims = dict(zip(order, shape))
            h, w, ch = dims["height"], dims["width"], shape[c]
        else:
            h, w, ch = shape
        if ch != 3:
            raise DatasetError(f"{self.path}: feature {name!r} has {ch} channels (shape {shape}); RGB video needs 3")
        return int(h), int(w)


def _read_info(root: Path) -> _Info:
    path = root / INFO
    info = _read_json(path, "meta/info.json (codebase_version, fps, features)")
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: top level must be an object with keys 'codebase_version', 'fps', 'features'")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise DatasetError(f"{path}: field 'codebase_version' is {version!r}; rnrdp reads {', '.join(SUPPORTED_VERSIONS)}")
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not fps > 0:
        raise DatasetError(f"{path}: field 'fps' is {fps!r}; a positive number is required")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(f"{path}: field 'features' is missing or not an object")
    data_path = info.get("data_path")
    if not isinstance(data_path, str) or not data_path:
        raise DatasetError(f"{path}: field 'data_path' is missing or not a string")
    chunks = info.get("chunks_size", 1000)
    if not isinstance(chunks, int) or chunks < 1:
        raise DatasetError(f"{path}: field 'chunks_size' is {chunks!r}; a positive integer is required")
    video_path = info.get("video_path")
    return _Info(root, path, version, float(fps), chunks, data_path, video_path if isinstance(video_path, str) else None,
                 features)


# ---------------------------------------------------------------------------------------
# episodes


@dataclass
class _Ep:
    index: int
    length: int
    data_file: Path
    videos: dict[str, tuple[Path, float]]  # feature -> (file, from_timestamp)


def _fmt(info: _Info, template: str, field_name: str, **values) -> Path:
    try:
        return info.root / template.format(**values)
    except (KeyError, IndexError, ValueError) as exc:
        raise DatasetError(f"{info.path}: field {field_name!r} ({template!r}) cannot be filled: {_first_line(exc)}") from exc


def _episodes_v3(info: _Info, cameras: dict) -> list[_Ep]:
    meta_dir = info.root / "meta" / "episodes"
    files = sorted(meta_dir.glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{meta_dir}: missing: a v3.0 dataset lists its episodes in meta/episodes/chunk-*/file-*.parquet")
    rows: list[dict] = []
    for f in files:
        cols = list(_V3_EPISODE_COLUMNS)
        for cam in cameras:
            cols += [f"videos/{cam}/chunk_index", f"videos/{cam}/file_index", f"videos/{cam}/from_timestamp"]
        rows += _read_parquet(f, cols).to_pylist()
    out = []
    for r in sorted(rows, key=lambda r: r["episode_index"]):
        data_file = _fmt(info, info.data_path, "data_path", chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
        videos = {}
        for cam in cameras:
            vf = _fmt(info, info.video_path, "video_path", video_key=cam, chunk_index=r[f"videos/{cam}/chunk_index"],
                      file_index=r[f"videos/{cam}/file_index"])
            videos[cam] = (vf, float(r[f"videos/{cam}/from_timestamp"]))
        out.append(_Ep(int(r["episode_index"]), int(r["length"]), data_file, videos))
    return out


def _episodes_v2(info: _Info, cameras: dict) -> list[_Ep]:
    path = info.root / "meta" / "episodes.jsonl"
    out = []
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing: a {info.version} dataset lists its episodes there") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot be read: {_first_line(exc)}") from exc
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
            idx, length = int(r["episode_index"]), int(r["length"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: line {n}: fields 'episode_index' / 'length' missing or malformed: "
                               f"{_first_line(exc)}") from exc
        chunk = idx // info.chunks_size
        data_file = _fmt(info, info.data_path, "data_path", episode_chunk=chunk, episode_index=idx)
        videos = {cam: (_fmt(info, info.video_path, "video_path", episode_chunk=chunk, video_key=cam, episode_index=idx), 0.0)
                  for cam in cameras}
        out.append(_Ep(idx, length, data_file, videos))
    if not out:
        raise DatasetError(f"{path}: holds no episodes")
    return sorted(out, key=lambda e: e.index)


# ---------------------------------------------------------------------------------------
# frame data


def _column_2d(table, name: str, width: int, file: Path) -> np.ndarray:
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if col.null_count:
        raise DatasetError(f"{file}: column {name!r} has {col.null_count} null rows")
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        if pa.types.is_fixed_size_list(t):
            got = {t.list_size}
        else:
            import pyarrow.compute as pc
            got = set(np.unique(pc.list_value_length(col).to_numpy(zero_copy_only=False)).tolist())
        if got != {width}:
            raise DatasetError(f"{file}: column {name!r} rows hold {sorted(got)} values; info.json says shape [{width}]")
        arr = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), width)
    elif pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
        if width != 1:
            raise DatasetError(f"{file}: column {name!r} holds scalars; info.json says shape [{width}]")
        arr = col.to_numpy(zero_copy_only=False)[:, None]
    else:
        raise DatasetError(f"{file}: column {name!r} has type {t}; a numeric vector is required")
    return validate_array(arr, file=file, key=name)


def _read_frames(info: _Info, eps: list[_Ep], widths: dict[str, int]) -> dict[int, dict[str, np.ndarray]]:
    """``{episode index: {feature: (length, width) float32}}`` for ``eps``, a file at a time."""
    by_file: dict[Path, list[_Ep]] = {}
    for e in eps:
        by_file.setdefault(e.data_file, []).append(e)
    out: dict[int, dict[str, np.ndarray]] = {}
    for file, file_eps in by_file.items():
        table = _read_parquet(file, ["episode_index", "frame_index", *widths])
        ep_col = table.column("episode_index").to_numpy()
        fr_col = table.column("frame_index").to_numpy()
        cols = {name: _column_2d(table, name, w, file) for name, w in widths.items()}
        for e in file_eps:
            rows = np.flatnonzero(ep_col == e.index)
            rows = rows[np.argsort(fr_col[rows], kind="stable")]
            if len(rows) != e.length or not np.array_equal(fr_col[rows], np.arange(e.length)):
                raise DatasetError(f"{file}: column 'frame_index' of episode {e.index}: {len(rows)} rows, expected frames "
                                   f"0..{e.length - 1} (the episode's 'length' is {e.length})")
            out[e.index] = {name: np.ascontiguousarray(c[rows]) for name, c in cols.items()}
    return out


# ---------------------------------------------------------------------------------------
# video


class _DecodedCache:
    """Decoded episodes, least recently used dropped first past ``RNRDP_VIDEO_CACHE_MB``."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self.bytes = 0

    def limit(self) -> int:
        return int(float(os.environ.get("RNRDP_VIDEO_CACHE_MB", "2048")) * (1 << 20))

    def get(self, key: tuple, make) -> np.ndarray:
        with self.lock:
            hit = self.items.get(key)
            if hit is not None:
                self.items.move_to_end(key)
                return hit
        frames = make()
        with self.lock:
            if key not in self.items:
                self.items[key] = frames
                self.bytes += frames.nbytes
            while self.bytes > self.limit() and len(self.items) > 1:
                _, old = self.items.popitem(last=False)
                self.bytes -= old.nbytes
        return frames


_CACHE = _DecodedCache()


def decode_segment(path: str | Path, start: float, n: int, fps: float, hw: tuple[int, int], *, what: str) -> np.ndarray:
    """Frames ``0..n-1`` of the segment starting at ``start`` seconds in video ``path``:
    frame ``i`` is the one shown at ``start + i / fps``.  DatasetError naming ``path`` and
    ``what`` when the file cannot be decoded, a frame is missing or its size is wrong."""
    import av

    out = np.empty((n, hw[0], hw[1], 3), np.uint8)
    got = np.zeros(n, bool)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: {what}: the file holds no video stream")
            stream = container.streams.video[0]
            if (stream.height, stream.width) != tuple(hw):
                raise DatasetError(f"{path}: {what}: frames are {stream.height}x{stream.width}, "
                                   f"info.json says {hw[0]}x{hw[1]}")
            if start > 0:
                container.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                i = round((float(frame.pts * stream.time_base) - start) * fps)
                if i < 0:
                    continue
                if i >= n:
                    break
                out[i] = frame.to_ndarray(format="rgb24")
                got[i] = True
    except DatasetError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise DatasetError(f"{path}: {what}: video cannot be decoded: {_first_line(exc)}") from exc
    if not got.all():
        missing = np.flatnonzero(~got)
        raise DatasetError(f"{path}: {what}: {len(missing)} of {n} frames missing from {start:.3f}s "
                           f"(first: frame {missing[0]}, at {start + missing[0] / fps:.3f}s)")
    return out


class VideoFrames(FrameSeq):
    """One episode's frames of one camera, in a video file from ``start`` seconds; decoded
    whole on first read and kept in a process-wide bounded cache."""

    def __init__(self, path: str | Path, start: float, fps: float, shape: tuple[int, ...], what: str):
        self.path, self.start, self.fps, self.what = str(path), float(start), float(fps), what
        self.shape = tuple(int(x) for x in shape)
        self.dtype = np.dtype(np.uint8)

    def frames(self) -> np.ndarray:
        key = (self.path, self.start, self.shape)
        return _CACHE.get(key, lambda: decode_segment(self.path, self.start, self.shape[0], self.fps, self.shape[1:3],
                                                       what=self.what))

    def read(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.shape[0]):
            raise IndexError(f"{self.path}: {self.what}: frame index out of range [0, {self.shape[0]})")
        return self.frames()[idx]


def _check_video(path: Path, hw: tuple[int, int], last: float, fps: float, what: str) -> None:
    """Decode the frame at ``last`` seconds (the file's last frame that an episode uses), so a
    missing, truncated or mis-sized file fails at load time, not in the middle of training."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing: {what} (the episode metadata points at it)")
    try:
        decode_segment(path, last, 1, fps, hw, what=what)
    except DatasetError as exc:
        if "frames missing" in str(exc) or "cannot be decoded" in str(exc):
            raise DatasetError(f"{path}: {what}: not a decodable video (truncated or damaged): no frame at "
                               f"{last:.3f}s") from exc
        raise


# ---------------------------------------------------------------------------------------


def _stats(root: Path, names: list[str]) -> dict[str, Any]:
    path = root / STATS
    if not path.is_file():
        return {}
    stats = _read_json(path, "meta/stats.json")
    if not isinstance(stats, dict):
        raise DatasetError(f"{path}: top level must be an object of per-feature stats")
    return {n: stats[n] for n in names if isinstance(stats.get(n), dict)}


def _task(root: Path) -> tuple[str | None, str | None, list[Path]]:
    path = root / RNRDP_META
    if not path.is_file():
        return None, None, []
    meta = _read_json(path, "meta/rnrdp.json")
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: top level must be an object with keys 'env_id', 'control_mode'")
    for k in ("env_id", "control_mode"):
        if meta.get(k) is not None and not isinstance(meta[k], str):
            raise DatasetError(f"{path}: field {k!r} must be a string or null, got {meta[k]!r}")
    return meta.get("env_id"), meta.get("control_mode"), [path]


def load_lerobot(path: str | Path, *, max_episodes: int | None = None) -> LeRobotDemoSet:
    """Load the LeRobot dataset folder ``path`` (see the module docstring)."""
    root = Path(path)
    info = _read_info(root)
    widths = {STATE: info.vector(STATE, True), ACTION: info.vector(ACTION, True)}
    env_width = info.vector(ENV_STATE, False)
    if env_width is not None:
        widths[ENV_STATE] = env_width
    cameras = info.cameras()
    eps = _episodes_v3(info, cameras) if info.version == "v3.0" else _episodes_v2(info, cameras)
    if max_episodes is not None:
        eps = eps[: max(0, max_episodes)]
    if not eps:
        raise DatasetError(f"{root}: no episodes to load (max_episodes={max_episodes})")
    bad = next((e for e in eps if e.length < 1), None)
    if bad is not None:
        raise DatasetError(f"{root}: episode {bad.index} has length {bad.length}; at least 1 frame is required")
    data = _read_frames(info, eps, widths)
    last: dict[tuple[str, Path], tuple[float, _Ep]] = {}  # (camera, file) -> its last frame used
    for e in eps:
        for cam, (vfile, start) in e.videos.items():
            t = start + (e.length - 1) / info.fps
            if (cam, vfile) not in last or t > last[cam, vfile][0]:
                last[cam, vfile] = (t, e)
    for (cam, vfile), (t, e) in sorted(last.items()):
        _check_video(vfile, cameras[cam], t, info.fps, f"feature {cam!r} of episode {e.index}")
    episodes = []
    for e in eps:
        cols = data[e.index]
        obs = cols[STATE] if ENV_STATE not in cols else np.concatenate([cols[STATE], cols[ENV_STATE]], axis=1)
        images = {image_key_for(cam): VideoFrames(vfile, start, info.fps, (e.length, *cameras[cam], 3),
                                                  f"feature {cam!r} of episode {e.index}")
                  for cam, (vfile, start) in e.videos.items()}
        episodes.append(Episode(obs=np.ascontiguousarray(obs), actions=cols[ACTION], images=images))
    check_episodes_agree(episodes, root, "observation.state|observation.images.*")
    env_id, control_mode, extra = _task(root)
    listing = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")) if info.version == "v3.0" \
        else [root / "meta" / "episodes.jsonl"]
    files = [info.path, *([root / STATS] if (root / STATS).is_file() else []), *extra, *listing,
             *sorted({e.data_file for e in eps}), *sorted({f for _, f in last})]
    named = {"obs": STATE if ENV_STATE not in widths else f"{STATE}+{ENV_STATE}", "actions": ACTION,
             **{image_key_for(c): c for c in cameras}}
    return LeRobotDemoSet(
        episodes=tuple(episodes), env_id=env_id, control_mode=control_mode, source=str(root),
        sha256=sha256_files(files), fps=info.fps, codebase_version=info.version,
        stats=_stats(root, list(widths)), features=named,
    )
