"""Camera observations for ``rnrdp-client --obs rgb|rgbd``: envs that see through a camera,
the obs spec a served model must agree with, and what the frames cost on the wire.

A camera env's observation is a dict ``{"state": (C,) float32, "<cam>_rgb": (H, W, 3)
uint8[, "<cam>_depth": (H, W, 1) uint16]}``, the keys :mod:`rnrdp.data.frames` names and
the visual demos hold: Adroit keeps only the hand's joint positions
(:data:`rnrdp_sim.cameras.PROPRIO_DIMS`) beside a :class:`~rnrdp_sim.cameras.MujocoCamera`
frame; ManiSkill3 runs in its own ``rgb``/``rgbd`` obs mode (``agent`` + ``extra`` state).
Frames travel as uint8 / uint16 ndarrays in the existing msgpack wire format, unchanged.
"""

from __future__ import annotations

import statistics
import time
from typing import Any, Mapping

import numpy as np

from rnrdp_sim.cameras import DEFAULT_CAMERA, PROPRIO_DIMS, MujocoCamera, image_keys, maniskill_frames, maniskill_state
from rnrdp_sim.envs import AdroitEnv, EnvSpec, EnvUnavailable, ManiSkill3Env, SimEnv, StepOut

__all__ = [
    "ObsChoice", "AdroitCameraEnv", "ManiSkill3CameraEnv", "make_camera_env", "obs_spec_for", "obs_spec_of_model",
    "obs_choice_from_spec", "spec_mismatch", "format_spec", "wire_cost",
]

ObsSpec = dict[str, tuple[tuple[int, ...], str]]  # key -> (one frame's shape, dtype name)


class ObsChoice:
    """``--obs`` / ``--camera`` / ``--size``: what a camera env renders.  ``camera`` is one
    name or several, comma-separated (``base_camera,hand_camera``)."""

    def __init__(self, mode: str, camera: str, size: int):
        self.mode, self.camera, self.size = mode, camera, int(size)
        self.cameras = tuple(c for c in camera.split(",") if c)
        if not self.cameras:
            raise ValueError("--camera needs a camera name")
        self.keys = tuple(k for c in self.cameras for k in image_keys(c, mode))

    def __repr__(self) -> str:
        return f"--obs {self.mode} --camera {self.camera} --size {self.size}"


def obs_spec_for(state_dim: int, choice: ObsChoice) -> ObsSpec:
    """The obs spec a camera env with ``choice`` and a ``state_dim`` state gives."""
    out: ObsSpec = {"state": ((state_dim,), "float32")}
    for k in choice.keys:
        out[k] = ((choice.size, choice.size, 3), "uint8") if k.endswith("_rgb") else ((choice.size, choice.size, 1), "uint16")
    return out


class AdroitCameraEnv(AdroitEnv):
    """An Adroit env observed through MuJoCo cameras plus the hand's joint positions."""

    def __init__(self, spec: EnvSpec, choice: ObsChoice):
        dims = PROPRIO_DIMS.get(spec.env_id)
        if dims is None:
            raise EnvUnavailable(f"camera observations are set up for {', '.join(PROPRIO_DIMS)} only, not {spec.env_id}")
        super().__init__(spec)
        self.choice, self._dims = choice, list(dims)
        self._cameras: list[MujocoCamera] = []
        try:
            for cam in choice.cameras:
                self._cameras.append(MujocoCamera(self._env.unwrapped.model, cam, choice.size, choice.mode))
        except (ValueError, RuntimeError) as e:
            self.close()
            raise EnvUnavailable(f"{spec.name}: {e}" if isinstance(e, ValueError) else str(e)) from None
        self.obs_dim = len(self._dims)
        self.obs_spec: ObsSpec = obs_spec_for(self.obs_dim, choice)

    def _observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        out = {"state": state[self._dims]}
        for cam in self._cameras:
            out.update(cam.render(self._env.unwrapped.data))
        return out

    def reset(self, seed: int) -> dict[str, np.ndarray]:  # type: ignore[override]
        return self._observe(super().reset(seed))

    def step(self, action: np.ndarray) -> StepOut:
        out = super().step(action)
        out.obs = self._observe(out.obs)
        return out

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "obs_mode": self.choice.mode, "camera": self.choice.camera,
                "obs_spec": {k: [list(s), d] for k, (s, d) in self.obs_spec.items()}}

    def close(self) -> None:
        for cam in self._cameras:
            cam.close()
        super().close()


class ManiSkill3CameraEnv(ManiSkill3Env):
    """A ManiSkill3 env in its ``rgb`` / ``rgbd`` obs mode, cameras at ``size`` x ``size``."""

    def __init__(self, spec: EnvSpec, choice: ObsChoice):
        self.choice = choice
        super().__init__(spec, obs_mode=choice.mode, sensor_configs={"width": choice.size, "height": choice.size})
        first = self._observe(self._first_obs)
        missing = [k for k in choice.keys if k not in first]
        if missing:
            cams = sorted({k.rsplit("_", 1)[0] for k in first if k != "state"})
            raise EnvUnavailable(f"{spec.env_id} has no camera for {', '.join(missing)}; its cameras: {', '.join(cams)}")
        self.obs_dim = int(first["state"].shape[0])
        self.obs_spec = obs_spec_for(self.obs_dim, choice)

    def _observe(self, raw: Any) -> dict[str, np.ndarray]:  # type: ignore[override]
        frames = maniskill_frames(raw, self.choice.mode)
        return {"state": maniskill_state(raw), **{k: v for k, v in frames.items() if k in self.choice.keys}}

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "obs_mode": self.choice.mode, "camera": self.choice.camera,
                "obs_spec": {k: [list(s), d] for k, (s, d) in self.obs_spec.items()}}


def make_camera_env(spec: EnvSpec, choice: ObsChoice) -> SimEnv:
    """The camera env for ``spec``; EnvUnavailable for simulators without one here."""
    if spec.family == "adroit":
        return AdroitCameraEnv(spec, choice)
    if spec.family == "maniskill3":
        return ManiSkill3CameraEnv(spec, choice)
    raise EnvUnavailable(f"camera observations are not wired for {spec.family} envs ({spec.env_id}); "
                         "use an Adroit or ManiSkill3 task")


# ---------------------------------------------------------------------------- the model's side


def obs_spec_of_model(meta: Mapping[str, Any]) -> ObsSpec:
    """The obs keys a served model takes (``/models``' ``obs_spec``); a server or model
    that lists none takes the state vector alone."""
    spec = meta.get("obs_spec")
    if isinstance(spec, Mapping) and spec:
        return {str(k): (tuple(int(x) for x in v["shape"]), str(v["dtype"])) for k, v in spec.items()}
    dim = meta.get("obs_dim")
    return {"state": (((int(dim),) if dim is not None else ()), "float32")}


def obs_choice_from_spec(spec: ObsSpec, family: str, mode: str | None = None, camera: str | None = None,
                         size: int | None = None) -> ObsChoice | None:
    """The camera settings that fit ``spec``, each one given (``mode``, ``camera``, ``size``)
    kept as given; None when ``spec`` takes no images and no ``mode`` asks for them."""
    cams = sorted({k.rsplit("_", 1)[0] for k in spec if k != "state"})
    if mode is None:
        if not cams:
            return None
        mode = "rgbd" if any(k.endswith("_depth") for k in spec) else "rgb"
    if mode == "state":
        return None
    if camera is None:  # every camera the model takes, else the family's usual one
        camera = ",".join(cams) if cams else DEFAULT_CAMERA.get(family, "base_camera")
    if size is None:
        first = camera.split(",")[0]
        shape = spec.get(f"{first}_rgb", spec.get(f"{first}_depth", ((84, 84, 3), "")))[0]
        size = int(shape[0]) if len(shape) == 3 and shape[0] == shape[1] else 84
    return ObsChoice(mode, camera, size)


def format_spec(spec: ObsSpec) -> str:
    return ", ".join(f"{k} {tuple(s)} {d}" for k, (s, d) in spec.items())


def spec_mismatch(model: ObsSpec, env: ObsSpec) -> str | None:
    """One line saying how the env's observation differs from the model's, else None."""
    if model == env:
        return None
    diffs = []
    for k in model:
        if k not in env:
            diffs.append(f"no {k}")
        elif model[k] != env[k] and not (k == "state" and model[k][0] == ()):
            diffs.append(f"{k} is {tuple(env[k][0])} {env[k][1]} (model: {tuple(model[k][0])} {model[k][1]})")
    diffs += [f"extra {k}" for k in env if k not in model]
    return "; ".join(diffs) or None


# ---------------------------------------------------------------------------- wire cost


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def wire_cost(obs: Mapping[str, Any] | np.ndarray, model: str | None, repeats: int = 50) -> dict[str, Any]:
    """What one act's observation costs on the wire, measured here with the wire format
    both sides use: the act request's bytes and its image bytes, and the median ms to
    encode it (the client's side) plus to decode it (the server's), with the frames and
    for the same message with ``state`` alone; their difference is the images' cost."""
    from rnrdp_client import wire

    payload = {str(k): np.asarray(v) for k, v in obs.items()} if isinstance(obs, Mapping) else np.asarray(obs)
    state_only = {"state": payload["state"]} if isinstance(payload, dict) else payload
    out: dict[str, Any] = {}
    for tag, p in (("", payload), ("state_", state_only)):
        msg = {"obs": p, "model": model}
        data = wire.encode(msg)
        out[f"{tag}request_bytes"] = len(data)
        out[f"{tag}encode_ms"] = _median_ms(lambda msg=msg: wire.encode(msg), repeats)
        out[f"{tag}decode_ms"] = _median_ms(lambda data=data: wire.decode(data), repeats)
    out["image_bytes"] = sum(int(v.nbytes) for k, v in payload.items() if k != "state") if isinstance(payload, dict) else 0
    out["image_codec_ms"] = max(0.0, out["encode_ms"] + out["decode_ms"] - out["state_encode_ms"] - out["state_decode_ms"])
    return out
