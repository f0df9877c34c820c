"""Camera frames from the simulators, in the keys and dtypes rnrdp's visual policies take.

Image keys are ``<camera>_rgb`` (``(H, W, 3)`` uint8) and ``<camera>_depth`` (``(H, W, 1)``
uint16 millimetres), as in :mod:`rnrdp.data.frames`.

* Adroit (MuJoCo): :class:`MujocoCamera` renders one named camera offscreen through
  MuJoCo's own renderer.  The GL backend is ``$MUJOCO_GL`` (``egl`` or ``osmesa`` on a
  machine without a display; :func:`default_gl` picks ``egl`` when unset), and it must be
  chosen before ``mujoco`` is first imported.  The Adroit models ask for a 4096-pixel
  shadow map and 8x multisampling, which cost 15-30x the rest of an 84x84 frame on a
  software rasteriser; both are switched off here (measured: ``bench/bench_render.py``).
* ManiSkill3 (SAPIEN): :func:`maniskill_frames` takes an ``rgb``/``rgbd`` observation's
  ``sensor_data`` apart.

Visual demos carry only the robot's own state beside the frames (no object poses: the
camera has to show the task); :data:`PROPRIO_DIMS` names which state dims those are.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Mapping

import numpy as np

__all__ = [
    "ADROIT_CAMERAS", "DEFAULT_CAMERA", "OBS_MODES", "PROPRIO_DIMS", "MujocoCamera",
    "default_gl", "image_keys", "maniskill_frames", "maniskill_state",
]

OBS_MODES = ("rgb", "rgbd")
# The Adroit models' cameras: ``vil_camera`` sees the whole table from the front and
# above (door, handle and hand; ball and target), ``fixed`` is close behind the hand.
ADROIT_CAMERAS = ("vil_camera", "fixed")
DEFAULT_CAMERA = {"adroit": "vil_camera", "maniskill3": "base_camera"}

# Indices into the state observation of what the robot knows about itself: the hand and
# arm joint positions (Door's obs starts with qpos[1:28], Relocate's with qpos[:30]); the
# rest of those obs vectors are object, handle and target positions.
PROPRIO_DIMS = {
    "AdroitHandDoor-v1": tuple(range(27)),
    "AdroitHandRelocate-v1": tuple(range(30)),
}

_DEPTH_MAX_MM = np.iinfo(np.uint16).max


def default_gl() -> str:
    """``$MUJOCO_GL``, set to ``egl`` when unset (a headless machine has no GLFW window)."""
    return os.environ.setdefault("MUJOCO_GL", "egl")


def image_keys(camera: str, obs_mode: str) -> tuple[str, ...]:
    """The image keys one camera gives in ``obs_mode`` (``rgb`` or ``rgbd``)."""
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs mode must be one of {', '.join(OBS_MODES)}, got {obs_mode!r}")
    return (f"{camera}_rgb",) + ((f"{camera}_depth",) if obs_mode == "rgbd" else ())


def depth_mm(metres: np.ndarray) -> np.ndarray:
    """``(H, W)`` float depth in metres -> ``(H, W, 1)`` uint16 millimetres (clipped)."""
    mm = np.rint(np.nan_to_num(np.asarray(metres, np.float64), nan=0.0, posinf=0.0) * 1000.0)
    return np.clip(mm, 0, _DEPTH_MAX_MM).astype(np.uint16)[..., None]


class MujocoCamera:
    """One named camera of a MuJoCo model, rendered offscreen at ``size`` x ``size``.

    ``render(data)`` -> ``{"<camera>_rgb": (size, size, 3) uint8}`` plus
    ``"<camera>_depth": (size, size, 1) uint16`` for ``obs_mode="rgbd"``.

    The GL context lives on a thread of its own and every render runs there: an EGL
    context is current in one thread at a time, and an env is built in one thread and
    stepped in another (``rnrdp-client --sessions``).
    """

    def __init__(self, model: Any, camera: str, size: int, obs_mode: str = "rgb"):
        default_gl()
        import mujoco

        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"camera {camera!r} is not in the model; it has {', '.join(map(str, names)) or 'none'}")
        if not 8 <= int(size) <= 1024:
            raise ValueError(f"image size must be in [8, 1024] pixels, got {size}")
        self.camera, self.size, self.keys = camera, int(size), image_keys(camera, obs_mode)
        # Shadow maps and multisampling are read from the model when the GL context is made.
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        self._gl = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"mujoco-gl-{camera}")
        try:
            self._renderer = self._gl.submit(mujoco.Renderer, model, self.size, self.size).result()
        except (ImportError, AttributeError, OSError, RuntimeError, mujoco.FatalError) as exc:
            self._gl.shutdown()
            raise RuntimeError(
                f"MuJoCo offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                f"({type(exc).__name__}: {exc}); set MUJOCO_GL=egl or osmesa before mujoco is imported and "
                "install the library (scripts/setup.sh: libegl1 libegl-mesa0 libgl1-mesa-dri, or libosmesa6)"
            ) from None
        flags = self._renderer.scene.flags
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            flags[flag] = 0

    def render(self, data: Any) -> dict[str, np.ndarray]:
        """The frames of ``data``'s current state (the caller waits; ``data`` is only read)."""
        return self._gl.submit(self._render, data).result()

    def _render(self, data: Any) -> dict[str, np.ndarray]:
        r = self._renderer
        r.update_scene(data, camera=self.camera)
        out = {self.keys[0]: r.render().copy()}
        if len(self.keys) == 2:
            r.enable_depth_rendering()
            try:
                out[self.keys[1]] = depth_mm(r.render())
            finally:
                r.disable_depth_rendering()
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._gl.submit(self._renderer.close).result()
            self._renderer = None
            self._gl.shutdown()


def _np(x: Any) -> np.ndarray:
    """numpy from a numpy array or a (CPU) torch tensor, without importing torch here."""
    if hasattr(x, "detach"):
        x = x.detach().cpu()
    return np.asarray(x)


def maniskill_frames(obs: Mapping[str, Any], obs_mode: str, env_index: int = 0) -> dict[str, np.ndarray]:
    """The camera frames of a ManiSkill3 ``rgb``/``rgbd`` observation, every camera.

    ``obs["sensor_data"][cam]["rgb"]`` ``(N, H, W, 3)`` uint8 -> ``"<cam>_rgb"`` ``(H, W, 3)``;
    ``["depth"]`` ``(N, H, W, 1)`` int16 mm -> ``"<cam>_depth"`` uint16 (negative: 0).
    """
    out: dict[str, np.ndarray] = {}
    for cam, data in sorted(obs["sensor_data"].items()):
        for key in image_keys(cam, obs_mode):
            x = _np(data[key.rsplit("_", 1)[1]])[env_index]
            out[key] = x.astype(np.uint8) if key.endswith("_rgb") else np.clip(x, 0, None).astype(np.uint16)
    return out


def maniskill_state(obs: Mapping[str, Any], env_index: int = 0) -> np.ndarray:
    """The robot's own state in a ManiSkill3 camera-mode observation, ``(C,)`` float32:
    ``agent/*`` then ``extra/*``, each in sorted key order, as the ManiSkill loader
    (:mod:`rnrdp.data.maniskill`) reads visual demos.  Camera modes leave object and
    goal poses out of ``extra``."""
    parts = []
    for top in ("agent", "extra"):
        group = obs.get(top) or {}
        parts += [_np(group[k])[env_index].reshape(-1) for k in sorted(group)]
    return np.concatenate(parts).astype(np.float32)
