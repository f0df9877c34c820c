"""``rnrdp-demos export-lerobot``: the project's demos as a LeRobot dataset (codebase v3.0).

    rnrdp-demos export-lerobot --data data/stackcube/trajectory.state.pd_ee_delta_pos.h5 --out data/stackcube-lerobot

``--data`` is anything ``rnrdp-train --data`` reads (ManiSkill .h5, Minari, D4RL, LeRobot).
Each step becomes one frame: ``observation.state`` = the observation the action was taken
from, ``action``; the final observation of a ManiSkill / Minari episode (after its last
action) has no frame, as training never uses it.  Each ``<camera>_rgb`` stream becomes a video
feature ``observation.images.<camera>``: one H.264 mp4 per camera holding the episodes back to
back.  Depth streams are left out (LeRobot's videos here are 8-bit colour).  Written with
pyarrow and PyAV; ``meta/rnrdp.json`` keeps the env id and control mode so ``rnrdp-train``
still refuses the dataset for another task.
"""

from __future__ import annotations

import argparse
import json
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


class ExportError(ValueError):
    """The demos cannot be written as asked; the message names the value."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, metavar="H5_OR_DIR", help="demos in any format rnrdp-train reads")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder to write (must not exist or be empty)")
    p.add_argument("--fps", type=int, default=20, help="frames per second recorded in info.json and the videos "
                   "(ManiSkill's 20 Hz control; default 20)")
    p.add_argument("--task-text", default=None, metavar="TEXT",
                   help="the episodes' task description (default: '<env id> demonstrations')")
    p.add_argument("--max-episodes", type=int, default=None, metavar="N", help="export only the first N episodes")
    p.add_argument("--crf", type=int, default=18, help="H.264 quality, 0 (lossless) to 51 (default 18)")
    p.add_argument("--pix-fmt", choices=["yuv420p", "yuv444p"], default="yuv420p",
                   help="video pixel format: yuv420p (what players and LeRobot's decoders all take; even frame sizes "
                   "only) or yuv444p (full-resolution colour)")
    p.add_argument("--data-file-mb", type=int, default=100,
                   help="start a new data parquet past this size (0: one file per episode; default 100)")
    p.add_argument("--video-file-mb", type=int, default=200,
                   help="start a new mp4 per camera past this size (0: one file per episode; default 200)")


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def _vector_stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return {k: v.tolist() for k, v in out.items()}


class _Pixels:
    """Per-channel running sums of frames scaled to [0, 1] (LeRobot's image stats, (3, 1, 1))."""

    def __init__(self) -> None:
        self.n, self.s, self.s2 = 0, np.zeros(3), np.zeros(3)
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> None:
        x = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self.n += len(x)
        self.s += x.sum(0)
        self.s2 += (x * x).sum(0)
        self.lo, self.hi = np.minimum(self.lo, x.min(0)), np.maximum(self.hi, x.max(0))

    def stats(self, frames: int) -> dict:
        mean = self.s / self.n
        std = np.sqrt(np.maximum(self.s2 / self.n - mean * mean, 0.0))
        col = lambda v: [[[float(c)]] for c in v]  # noqa: E731
        return {"min": col(self.lo), "max": col(self.hi), "mean": col(mean), "std": col(std), "count": [frames]}


class _Video:
    """The current mp4 of one camera; episodes are appended back to back."""

    def __init__(self, root: Path, feature: str, hw: tuple[int, int], args) -> None:
        self.root, self.feature, self.hw, self.args = root, feature, hw, args
        self.chunk, self.file, self.frames, self.container = 0, 0, 0, None

    def path(self) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.feature, chunk_index=self.chunk, file_index=self.file)

    def _open(self) -> None:
        import av

        self.path().parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path()), "w")
        s = self.container.add_stream("libx264", rate=self.args.fps, options={"crf": str(self.args.crf), "g": "2"})
        s.height, s.width = self.hw
        s.pix_fmt = self.args.pix_fmt
        self.stream = s

    def append(self, frames: np.ndarray) -> dict:
        """Encode ``frames (T, H, W, 3)`` uint8; the episode's ``videos/<feature>/...`` fields."""
        import av

        if self.container is None:
            self._open()
        start = self.frames
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts, frame.time_base = self.frames, Fraction(1, self.args.fps)
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.frames += 1
        fields = {f"videos/{self.feature}/chunk_index": self.chunk, f"videos/{self.feature}/file_index": self.file,
                  f"videos/{self.feature}/from_timestamp": start / self.args.fps,
                  f"videos/{self.feature}/to_timestamp": self.frames / self.args.fps}
        if self.path().stat().st_size >= self.args.video_file_mb * (1 << 20):
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
            self.frames = 0
        return fields

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None


def _cameras(demos, pix_fmt: str, log) -> dict[str, str]:
    """``{rnrdp image key: LeRobot feature}`` of the rgb streams."""
    out = {}
    for key, (shape, _) in demos.image_keys.items():
        if not key.endswith("_rgb"):
            log(f"rnrdp-demos export-lerobot: {key}: depth stream left out (LeRobot videos here are 8-bit colour)")
            continue
        if pix_fmt == "yuv420p" and (shape[0] % 2 or shape[1] % 2):
            raise ExportError(f"camera {key!r} frames are {shape[0]}x{shape[1]}: --pix-fmt yuv420p needs even sizes; "
                              "pass --pix-fmt yuv444p")
        out[key] = "observation.images." + key[: -len("_rgb")]
    return out


def _features(demos, cameras: dict[str, str], fps: int, pix_fmt: str) -> dict:
    feats = {
        "observation.state": {"dtype": "float32", "shape": [demos.obs_dim],
                              "names": [f"state_{i}" for i in range(demos.obs_dim)]},
        "action": {"dtype": "float32", "shape": [demos.act_dim], "names": [f"action_{i}" for i in range(demos.act_dim)]},
    }
    for key, feature in cameras.items():
        h, w, _ = demos.image_keys[key][0]
        feats[feature] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                          "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": pix_fmt,
                                   "video.fps": fps, "video.channels": 3, "has_audio": False, "is_depth_map": False}}
    feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for name in INDEX_FEATURES[1:]:
        feats[name] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _tasks_table(task: str):
    import pyarrow as pa

    # pandas metadata makes 'task' the frame's index, as LeRobot's tasks.parquet has it
    meta = {"index_columns": ["task"], "column_indexes": [],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                         "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task], pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


def export_lerobot(demos, out: str | Path, args, log=print) -> dict:
    """Write ``demos`` (a :class:`rnrdp.data.DemoSet`) under ``out``; a summary dict."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"--out {out}: exists and is not an empty folder")
    if args.fps < 1:
        raise ExportError(f"--fps must be >= 1, got {args.fps}")
    if not 0 <= args.crf <= 51:
        raise ExportError(f"--crf must be in 0..51, got {args.crf}")
    for flag in ("data_file_mb", "video_file_mb"):
        if getattr(args, flag) < 0:
            raise ExportError(f"--{flag.replace('_', '-')} must be >= 0, got {getattr(args, flag)}")
    cameras = _cameras(demos, args.pix_fmt, log)
    features = _features(demos, cameras, args.fps, args.pix_fmt)
    task = args.task_text or f"{demos.env_id or 'rnrdp'} demonstrations"
    vec = lambda n: pa.list_(pa.float32(), n)  # noqa: E731
    schema = pa.schema([("observation.state", vec(demos.obs_dim)), ("action", vec(demos.act_dim)),
                        ("timestamp", pa.float32()), *[(n, pa.int64()) for n in INDEX_FEATURES[1:]]])
    videos = {key: _Video(out, feature, tuple(demos.image_keys[key][0][:2]), args) for key, feature in cameras.items()}
    pixels = {key: _Pixels() for key in cameras}
    chunk, file, writer, index = 0, 0, None, 0
    rows, all_obs, all_act = [], [], []
    try:
        for e, ep in enumerate(demos.episodes):
            T = len(ep.actions)
            obs, act = np.ascontiguousarray(ep.obs[:T]), ep.actions
            path = out / DATA_PATH.format(chunk_index=chunk, file_index=file)
            if writer is None:
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema)
            frame = np.arange(T, dtype=np.int64)
            writer.write_table(pa.table({
                "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(obs.reshape(-1)), demos.obs_dim),
                "action": pa.FixedSizeListArray.from_arrays(pa.array(act.reshape(-1)), demos.act_dim),
                "timestamp": pa.array((frame / args.fps).astype(np.float32)),
                "frame_index": frame, "episode_index": np.full(T, e, np.int64), "index": index + frame,
                "task_index": np.zeros(T, np.int64)}, schema=schema))
            row = {"episode_index": e, "tasks": [task], "length": T, "data/chunk_index": chunk, "data/file_index": file,
                   "dataset_from_index": index, "dataset_to_index": index + T}
            for key, video in videos.items():
                frames = np.asarray(ep.images[key].read(frame))
                pixels[key].add(frames[:: max(1, T // 16)])
                row.update(video.append(frames))
            for name, x in (("observation.state", obs), ("action", act)):
                row.update({f"stats/{name}/{k}": v for k, v in _vector_stats(x).items()})
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
            rows.append(row)
            all_obs.append(obs)
            all_act.append(act)
            index += T
            if path.stat().st_size >= args.data_file_mb * (1 << 20):
                writer.close()
                writer = None
                chunk, file = _next_file(chunk, file)
    finally:
        if writer is not None:
            writer.close()
        for video in videos.values():
            video.close()
    meta = out / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), out / EPISODES_PATH)
    pq.write_table(_tasks_table(task), meta / "tasks.parquet")
    n = len(rows)
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": n, "total_frames": index,
            "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
            # LeRobot wants sizes > 0 here; 0 only meant "a file per episode" to this export
            "data_files_size_in_mb": max(1, args.data_file_mb), "video_files_size_in_mb": max(1, args.video_file_mb),
            "fps": args.fps, "splits": {"train": f"0:{n}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH if cameras else None, "features": features}
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    frame_ids = np.concatenate([np.arange(len(a)) for a in all_act])
    stats = {"observation.state": _vector_stats(np.concatenate(all_obs)), "action": _vector_stats(np.concatenate(all_act)),
             "timestamp": _vector_stats((frame_ids / args.fps)[:, None]),
             "frame_index": _vector_stats(frame_ids[:, None]),
             "episode_index": _vector_stats(np.repeat(np.arange(n), [len(a) for a in all_act])[:, None]),
             "index": _vector_stats(np.arange(index)[:, None]), "task_index": _vector_stats(np.zeros((index, 1)))}
    stats.update({cameras[k]: p.stats(index) for k, p in pixels.items()})
    (meta / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
    (meta / "rnrdp.json").write_text(json.dumps({
        "env_id": demos.env_id, "control_mode": demos.control_mode, "source": demos.source,
        "source_sha256": demos.sha256, "video_codec": "libx264" if cameras else None,
        "video_crf": args.crf if cameras else None}, indent=4) + "\n")
    return {"out": str(out), "episodes": n, "frames": index, "cameras": sorted(cameras.values()),
            "codec": "h264 (libx264)" if cameras else None}


def run(args) -> int:
    from rnrdp.data import DatasetError, find_dataset, load_demos

    try:
        if args.max_episodes is not None and args.max_episodes < 1:
            raise ExportError(f"--max-episodes must be >= 1, got {args.max_episodes}")
        data, _ = find_dataset(args.data)
        demos = load_demos(data, max_episodes=args.max_episodes)
        summary = export_lerobot(demos, args.out, args, log=lambda line: print(line, file=sys.stderr))
    except (DatasetError, ExportError) as exc:
        print(f"rnrdp-demos export-lerobot: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0
