"""Camera frames of one episode, read lazily.

A demonstration with cameras holds far more image bytes than fit in memory for a few
hundred episodes (Door, 100 episodes x 300 steps x 84x84x3 is 635 MB; at 128x128, 1.5 GB),
so an :class:`Episode` carries its frames as :class:`FrameSeq` objects that know where the
frames live and read only the rows a training batch asks for.

Image observation keys are named ``<camera>_rgb`` (``(H, W, 3)`` uint8) and
``<camera>_depth`` (``(H, W, 1)`` uint16 millimetres); the state vector stays ``obs``.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import h5py
import numpy as np

__all__ = ["FrameSeq", "ArrayFrames", "HDF5Frames", "IMAGE_DTYPES", "image_kind"]

IMAGE_DTYPES = {"rgb": np.dtype(np.uint8), "depth": np.dtype(np.uint16)}


def image_kind(key: str) -> str:
    """``"rgb"`` or ``"depth"`` from an image key's suffix; ValueError for anything else."""
    for kind in IMAGE_DTYPES:
        if key.endswith("_" + kind) and len(key) > len(kind) + 1:
            return kind
    raise ValueError(f"image key {key!r} must end in '_rgb' or '_depth' (for example 'base_camera_rgb')")


class FrameSeq:
    """``(T, H, W, C)`` frames of one camera stream; :meth:`read` fetches rows by index."""

    shape: tuple[int, ...]
    dtype: np.dtype

    def __len__(self) -> int:
        return int(self.shape[0])

    def read(self, idx: np.ndarray) -> np.ndarray:
        """``idx (n,)`` integer rows (any order, repeats allowed) -> ``(n, H, W, C)``."""
        raise NotImplementedError

    def check(self, key: str, rows: int) -> None:
        """ValueError unless this is a 4-D stream of ``rows`` frames in ``key``'s dtype."""
        kind = image_kind(key)
        want = IMAGE_DTYPES[kind]
        channels = 3 if kind == "rgb" else 1
        if len(self.shape) != 4 or self.shape[-1] != channels or self.dtype != want:
            raise ValueError(
                f"images[{key!r}] must be (T, H, W, {channels}) {want}, got {self.shape} {self.dtype}"
            )
        if self.shape[0] != rows:
            raise ValueError(f"images[{key!r}] has {self.shape[0]} frames, expected {rows} (one per observation)")


class ArrayFrames(FrameSeq):
    """Frames already in memory (freshly rendered, or small test data)."""

    def __init__(self, frames: np.ndarray):
        self.frames = np.asarray(frames)
        self.shape = tuple(self.frames.shape)
        self.dtype = self.frames.dtype

    def read(self, idx: np.ndarray) -> np.ndarray:
        return self.frames[np.asarray(idx, dtype=np.int64)]


class HDF5Frames(FrameSeq):
    """Frames in one HDF5 dataset, opened on first read in each process and thread (h5py
    handles must not cross a fork, and one handle is not safe for concurrent reads).

    ``dtype`` is what :meth:`read` returns; a dataset stored in another integer dtype
    (ManiSkill writes depth as int16 mm) is clipped to ``dtype``'s range and cast per read."""

    _handles = threading.local()

    def __init__(self, path: str | Path, key: str, shape: tuple[int, ...], dtype: np.dtype):
        self.path = str(path)
        self.key = key
        self.shape = tuple(int(x) for x in shape)
        self.dtype = np.dtype(dtype)

    @classmethod
    def of(cls, path: str | Path, dataset: h5py.Dataset, dtype: np.dtype | None = None) -> "HDF5Frames":
        return cls(path, dataset.name, dataset.shape, dataset.dtype if dtype is None else dtype)

    def _file(self) -> h5py.File:
        cache = getattr(self._handles, "files", None)
        if cache is None or getattr(self._handles, "pid", None) != os.getpid():
            cache = self._handles.files = {}
            self._handles.pid = os.getpid()
        f = cache.get(self.path)
        if f is None:
            f = cache[self.path] = h5py.File(self.path, "r")
        return f

    def read(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size == 0:
            return np.empty((0, *self.shape[1:]), dtype=self.dtype)
        # h5py fancy indexing wants increasing unique rows: read those, then scatter back
        rows, inverse = np.unique(idx, return_inverse=True)
        if rows[0] < 0 or rows[-1] >= self.shape[0]:
            raise IndexError(f"{self.path}:{self.key}: frame index out of range [0, {self.shape[0]})")
        data = self._file()[self.key][rows]
        if data.dtype != self.dtype:
            info = np.iinfo(self.dtype)
            data = np.clip(data, info.min, info.max).astype(self.dtype)
        return data[inverse.reshape(-1)]
