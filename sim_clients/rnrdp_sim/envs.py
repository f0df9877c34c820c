"""Simulator adapters: the paper's short task names mapped to real envs, one small interface.

Every adapter gives the runner the same thing: ``reset(seed) -> obs``, ``step(action) ->
StepOut``, the obs/action dims, the control rate of the simulated robot, and the episode
length from the paper's Table 7 (not the registry default).

Three families:

* ``adroit``      -- gymnasium-robotics (MuJoCo); needs only pip.
* ``maniskill3``  -- mani-skill 3 / sapien 3; needs a Vulkan device even for state
                     observations (Mesa 25 lavapipe on a GPU-less machine).
* ``maniskill2``  -- mani-skill2 / sapien 2 in its own venv, ``.venv-ms2`` (sapien 2 and 3
                     cannot share one), with the project's Vulkan layer on lavapipe;
                     PushChair / TurnFaucet use PartNet-Mobility models, or the project's
                     stand-ins (written once to a cache folder when none are found).
                     ``rnrdp-client`` run from another venv re-runs itself in
                     ``.venv-ms2`` (:func:`maniskill2_client`).

When a simulator, its assets or its rendering device is missing, :class:`EnvUnavailable`
carries a message saying what is missing and how to get it.  Nothing here imports torch:
ManiSkill returns torch tensors, which are converted through the array protocol.
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rnrdp.config import TASKS, TaskPreset


class EnvUnavailable(RuntimeError):
    """The simulator, its assets or its rendering device is missing; the message says what to do."""


# ---------------------------------------------------------------------------- resolution

ADROIT_IDS = {"AdroitHandRelocate-v1", "AdroitHandDoor-v1", "AdroitHandPen-v1", "AdroitHandHammer-v1"}
MANISKILL2_IDS = {"StackCube-v0", "TurnFaucet-v0", "PushChair-v1"}
# ManiSkill2 tasks whose models come from PartNet-Mobility, and the asset id of its downloader.
MANISKILL2_ASSETS = {"TurnFaucet-v0": "partnet_mobility_faucet", "PushChair-v1": "partnet_mobility_chair"}

ADROIT_HZ = 100.0  # frame_skip 5 x 2 ms
MANISKILL_HZ = 20.0


@dataclass(frozen=True)
class EnvSpec:
    """Where a task lives and how it is run; resolved from a short name or a full env id."""

    name: str  # short name (``Relocate``) or the env id when no preset exists
    env_id: str
    family: str  # adroit | maniskill3 | maniskill2
    control_mode: str | None
    max_episode_steps: int
    control_hz: float
    obs_dim: int | None = None  # expected (preset); the live env is authoritative
    action_dim: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "env_id": self.env_id,
            "family": self.family,
            "control_mode": self.control_mode,
            "max_episode_steps": self.max_episode_steps,
            "control_hz": self.control_hz,
        }


def _family_of(env_id: str) -> str:
    if env_id in ADROIT_IDS or env_id.startswith("AdroitHand"):
        return "adroit"
    if env_id in MANISKILL2_IDS or env_id.endswith("-v0"):
        return "maniskill2"
    return "maniskill3"


def _from_preset(t: TaskPreset) -> EnvSpec:
    fam = _family_of(t.env_id)
    return EnvSpec(
        name=t.name,
        env_id=t.env_id,
        family=fam,
        control_mode=t.control_mode,
        max_episode_steps=t.max_episode_steps,
        control_hz=t.control_hz,
        obs_dim=t.obs_dim,
        action_dim=t.action_dim,
    )


def known_names() -> list[str]:
    return [t.name for t in TASKS.values()]


def resolve_env(name: str, control_mode: str | None = None, max_episode_steps: int | None = None) -> EnvSpec:
    """``Relocate`` / ``AdroitHandRelocate-v1`` / ``StackCube`` / ``StackCube-v0`` / any ManiSkill3 id.

    Short names and env ids of the paper's tasks get the paper's episode length and
    control mode.  Other env ids are accepted: ``AdroitHand*`` runs on gymnasium-robotics,
    ``*-v0`` on ManiSkill2, the rest on ManiSkill3 (episode length then comes from
    ``max_episode_steps`` or, failing that, the registry).
    """
    key = name.strip().lower()
    preset = TASKS.get(key)
    if preset is None:
        for t in TASKS.values():
            if t.env_id.lower() == key:
                preset = t
                break
    if preset is not None:
        spec = _from_preset(preset)
    else:
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_\-]*-v\d+", name.strip()):
            raise EnvUnavailable(
                f"unknown environment {name!r}: use a short name ({', '.join(known_names())}) "
                "or a full env id such as AdroitHandRelocate-v1 or PickCube-v1"
            )
        env_id = name.strip()
        fam = _family_of(env_id)
        spec = EnvSpec(
            name=env_id,
            env_id=env_id,
            family=fam,
            control_mode=None,  # the env's default; read back from the live env
            max_episode_steps=0,  # 0: take the registry's, filled in when the env is made
            control_hz=ADROIT_HZ if fam == "adroit" else MANISKILL_HZ,
        )
    changes: dict[str, Any] = {}
    if control_mode is not None:
        if spec.family == "adroit":
            raise EnvUnavailable("Adroit envs have a single control mode (absolute joint positions); drop --control-mode")
        changes["control_mode"] = control_mode
    if max_episode_steps is not None:
        changes["max_episode_steps"] = int(max_episode_steps)
    if changes:
        spec = EnvSpec(**{**spec.__dict__, **changes})
    return spec


# ---------------------------------------------------------------------------- adapters


@dataclass
class StepOut:
    obs: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    success: bool
    flags: dict[str, bool] = field(default_factory=dict)  # the step's other yes/no facts (:func:`phase_flags`)


def _to_numpy(x: Any) -> np.ndarray:
    """numpy array from a numpy array or a (possibly CUDA) torch tensor, without importing torch."""
    if hasattr(x, "detach"):
        x = x.detach()
    if hasattr(x, "cpu"):
        x = x.cpu()
    return np.asarray(x)


def _scalar(x: Any) -> float:
    return float(_to_numpy(x).reshape(-1)[0])


def _flag(x: Any) -> bool:
    return bool(_to_numpy(x).reshape(-1)[0])


def phase_flags(info: dict) -> dict[str, bool]:
    """The single yes/no entries of a step's ``info`` other than ``success``: ManiSkill's
    task stages (StackCube's ``is_cubeA_grasped``, ``is_cubeA_on_cubeB``, ...), which say
    how far a failed episode got.  Numbers and arrays of several values are left out."""
    out: dict[str, bool] = {}
    for k, v in info.items():
        if k == "success":
            continue
        if isinstance(v, (bool, np.bool_)):
            out[k] = bool(v)
        elif str(getattr(v, "dtype", "")) in ("bool", "torch.bool"):
            a = _to_numpy(v)
            if a.size == 1:
                out[k] = bool(a.reshape(-1)[0])
    return out


class SimEnv:
    """Common interface of the adapters."""

    spec: EnvSpec
    obs_dim: int
    action_dim: int
    control_hz: float
    max_episode_steps: int
    action_low: np.ndarray
    action_high: np.ndarray
    control_mode: str | None = None  # as the live env reports it
    success_key = "success"

    def reset(self, seed: int) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, action: np.ndarray) -> StepOut:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        pass

    def clip(self, action: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(action, dtype=np.float32).reshape(self.action_dim), self.action_low, self.action_high)

    def describe(self) -> dict[str, Any]:
        d = self.spec.to_dict()
        d.update(
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            control_mode=self.control_mode,
            control_hz=self.control_hz,
            max_episode_steps=self.max_episode_steps,
            success_key=self.success_key,
        )
        return d


def _missing_module(mod: str) -> bool:
    try:
        return importlib.util.find_spec(mod) is None
    except (ImportError, ValueError):
        return True


class AdroitEnv(SimEnv):
    def __init__(self, spec: EnvSpec):
        _check_adroit(spec)
        import contextlib
        import io

        import gymnasium as gym

        # gymnasium-robotics prints a notice about its *Dense* variants' rewards on import;
        # the sparse v1 tasks used here are unaffected, so keep it off the terminal.
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.spec = spec
        kwargs: dict[str, Any] = {}
        if spec.max_episode_steps > 0:
            # gymnasium-robotics registers 200 for every Adroit task; the paper's lengths differ.
            kwargs["max_episode_steps"] = spec.max_episode_steps
        try:
            self._env = gym.make(spec.env_id, **kwargs)
        except gym.error.Error as e:
            raise EnvUnavailable(f"gymnasium-robotics cannot make {spec.env_id!r}: {e}") from None
        u = self._env.unwrapped
        self.control_hz = 1.0 / (float(u.frame_skip) * float(u.model.opt.timestep))
        self.max_episode_steps = spec.max_episode_steps or int(self._env.spec.max_episode_steps or 200)
        self.obs_dim = int(np.prod(self._env.observation_space.shape))
        self.action_dim = int(np.prod(self._env.action_space.shape))
        self.action_low = np.asarray(self._env.action_space.low, np.float32)
        self.action_high = np.asarray(self._env.action_space.high, np.float32)

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self._env.reset(seed=int(seed))
        return np.asarray(obs, np.float32).reshape(-1)

    def step(self, action: np.ndarray) -> StepOut:
        obs, r, term, trunc, info = self._env.step(self.clip(action).astype(np.float64))
        return StepOut(
            np.asarray(obs, np.float32).reshape(-1), float(r), bool(term), bool(trunc), bool(info.get("success", False)),
            phase_flags(info),
        )

    def close(self) -> None:
        self._env.close()


_VULKAN_HINT = (
    "ManiSkill3 (sapien 3) needs a Vulkan device even for state observations, and none was usable{why}. "
    "On a machine without a GPU install Mesa 25 lavapipe: run scripts/setup.sh as root, or "
    "apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1 vulkan-tools "
    "(Debian bookworm's own Mesa 22 lacks VK_KHR_external_semaphore_fd). "
    "Check with: vulkaninfo --summary (it should list 'llvmpipe'). "
    "With a GPU, install its vendor's Vulkan driver instead."
)


def _looks_like_vulkan_error(e: BaseException) -> bool:
    s = f"{type(e).__name__}: {e}".lower()
    return any(k in s for k in ("vk::", "vulkan", "rendering device", "errorincompatibledriver", "errorinitializationfailed"))


class ManiSkill3Env(SimEnv):
    """``obs_mode`` / ``sensor_configs``: ManiSkill's own; a mode other than ``state``
    needs a subclass that turns its dict observation into rnrdp's (:mod:`rnrdp_sim.visual`)."""

    def __init__(self, spec: EnvSpec, obs_mode: str = "state", sensor_configs: dict | None = None):
        _check_maniskill3(spec)
        import gymnasium as gym

        try:
            import mani_skill.envs  # noqa: F401 - registers the envs
        except Exception as e:  # noqa: BLE001 - report, never a traceback
            if _looks_like_vulkan_error(e):
                raise EnvUnavailable(_VULKAN_HINT.format(why=f" ({e})")) from None
            raise EnvUnavailable(f"importing ManiSkill3 failed: {type(e).__name__}: {e}") from None
        self.spec = spec
        if spec.env_id not in gym.registry:
            raise EnvUnavailable(
                f"ManiSkill3 {_installed_version('mani_skill')} has no env {spec.env_id!r}"
                + (". ManiSkill2 ids end in -v0" if spec.env_id.endswith("-v0") else "")
            )
        kwargs: dict[str, Any] = dict(obs_mode=obs_mode, num_envs=1, sim_backend="cpu", render_mode=None)
        if sensor_configs:
            kwargs["sensor_configs"] = sensor_configs
        if spec.control_mode:
            kwargs["control_mode"] = spec.control_mode
        if spec.max_episode_steps > 0:
            kwargs["max_episode_steps"] = spec.max_episode_steps
        try:
            self._env = gym.make(spec.env_id, **kwargs)
            self._first_obs, _ = self._env.reset(seed=0)
        except Exception as e:  # noqa: BLE001
            if _looks_like_vulkan_error(e):
                raise EnvUnavailable(_VULKAN_HINT.format(why=f" ({type(e).__name__}: {e})")) from None
            raise EnvUnavailable(f"ManiSkill3 cannot make {spec.env_id!r} with {kwargs}: {type(e).__name__}: {e}") from None
        u = self._env.unwrapped
        self.control_hz = float(getattr(u, "control_freq", None) or MANISKILL_HZ)
        self.control_mode = getattr(u, "control_mode", None) or spec.control_mode
        reg_steps = getattr(self._env.spec, "max_episode_steps", None) or getattr(u, "max_episode_steps", None)
        self.max_episode_steps = spec.max_episode_steps or int(reg_steps or 100)
        obs_shape = self._env.observation_space.shape
        act_space = getattr(u, "single_action_space", None) or self._env.action_space
        self.obs_dim = int(obs_shape[-1]) if obs_shape else 0  # a dict obs space: the subclass sets it
        self.action_dim = int(np.prod(act_space.shape))
        self.action_low = np.asarray(act_space.low, np.float32).reshape(-1)
        self.action_high = np.asarray(act_space.high, np.float32).reshape(-1)

    def _observe(self, obs: Any) -> Any:
        return _to_numpy(obs).astype(np.float32).reshape(-1)

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self._env.reset(seed=int(seed))
        return self._observe(obs)

    def step(self, action: np.ndarray) -> StepOut:
        obs, r, term, trunc, info = self._env.step(self.clip(action).reshape(1, -1))
        succ = info.get("success", False)
        return StepOut(self._observe(obs), _scalar(r), _flag(term), _flag(trunc), _flag(succ), phase_flags(info))

    def close(self) -> None:
        self._env.close()


def _installed_version(dist: str) -> str:
    try:
        from importlib.metadata import version

        return version(dist)
    except Exception:  # noqa: BLE001
        return "(installed)"


# Where .venv-ms2 is when not beside the checkout, and the mark of a process that is itself
# the re-run (it must not re-run again: a .venv-ms2 without mani_skill2 would loop).
MS2_VENV_VAR = "RNRDP_MS2_VENV"
MS2_RERUN_VAR = "RNRDP_MS2_RERUN"
MS2_SETUP = "bash scripts/setup-ms2.sh"
_CHECKOUT = Path(__file__).resolve().parents[2]  # an editable install's checkout


def maniskill2_setup_command() -> str:
    """The command that makes ``.venv-ms2``, as typed from the working folder."""
    script = _CHECKOUT / "scripts" / "setup-ms2.sh"
    if script.is_file() and Path.cwd().resolve() != _CHECKOUT:
        return f"bash {script}"
    return MS2_SETUP


def maniskill2_missing_message(spec: EnvSpec, what: str) -> str:
    """One line: what is missing, and the command that makes ``.venv-ms2``."""
    assets = MANISKILL2_ASSETS.get(spec.env_id)
    line = (f"{spec.name} ({spec.env_id}) runs on ManiSkill2, and {what}: ManiSkill2 needs sapien 2, which cannot "
            f"share an environment with ManiSkill3's sapien 3, so it runs from .venv-ms2 (the [maniskill2] extra "
            f"and the Vulkan layer sapien 2 needs on lavapipe); make it with `{maniskill2_setup_command()}` (as root)")
    if assets:
        # the stand-ins are written on first use; the real models are the user's to fetch
        line += (f"; its PartNet-Mobility models are optional (.venv-ms2/bin/python -m "
                 f"mani_skill2.utils.download_asset {assets}; stand-ins are used without them)")
    return line


def maniskill2_assets_message(spec: EnvSpec, e: Exception) -> str:
    """One line: the models are missing and the stand-in cache could not stand in."""
    assets = MANISKILL2_ASSETS.get(spec.env_id)
    return (f"{spec.name} ({spec.env_id}): {e}; download the real ones into $MS2_ASSET_DIR (.venv-ms2/bin/python -m "
            f"mani_skill2.utils.download_asset {assets}) or write the project's stand-ins there "
            f"(rnrdp-demos ms2-assets --out \"${{MS2_ASSET_DIR:-data}}\")")


def needs_maniskill2_venv(spec: EnvSpec) -> bool:
    """``spec`` runs on ManiSkill2 and this interpreter lacks it (so its command belongs in ``.venv-ms2``)."""
    return spec.family == "maniskill2" and _missing_module("mani_skill2")


def maniskill2_venv() -> Path:
    """``$RNRDP_MS2_VENV``, else the ``.venv-ms2`` beside this checkout (``scripts/setup-ms2.sh``
    makes it there), else the one in the working folder."""
    given = os.environ.get(MS2_VENV_VAR)
    if given:
        return Path(given)
    checkout = _CHECKOUT / ".venv-ms2"
    return checkout if checkout.is_dir() or not (Path.cwd() / ".venv-ms2").is_dir() else Path.cwd() / ".venv-ms2"


def maniskill2_client(spec: EnvSpec, tool: str = "rnrdp-client") -> Path:
    """``.venv-ms2``'s ``tool`` to re-run a command for ``spec`` with, or :class:`EnvUnavailable`
    (one line) when there is none, or when this process already is that re-run."""
    venv = maniskill2_venv()
    exe = venv / "bin" / tool
    if os.environ.get(MS2_RERUN_VAR):
        raise EnvUnavailable(
            f"{spec.name} ({spec.env_id}) runs on ManiSkill2, but this command was already re-run in {sys.prefix} "
            f"({MS2_RERUN_VAR} is set) and mani_skill2 is not installed there either: repair {venv} with "
            f"`{maniskill2_setup_command()}` (as root)")
    if not os.access(exe, os.X_OK):
        raise EnvUnavailable(
            f"{spec.name} ({spec.env_id}) runs on ManiSkill2, which needs an environment of its own (sapien 2 cannot "
            f"share one with ManiSkill3's sapien 3); mani_skill2 is not installed here and there is no {exe}: make "
            f".venv-ms2 (the [maniskill2] extra) with `{maniskill2_setup_command()}` (as root), then run this command "
            "again")
    return exe


class ManiSkill2Env(SimEnv):
    """A ManiSkill2 task; PushChair / TurnFaucet use real PartNet-Mobility models when
    ``$MS2_ASSET_DIR`` has them, else the project's stand-ins (``assets`` says which)."""

    assets: str | None = None  # "PartNet-Mobility" | "stand-in assets" | None (no articulated models)

    def __init__(self, spec: EnvSpec):
        _check_maniskill2(spec)
        import gymnasium as gym

        from rnrdp_sim import ms2_assets, ms2_vulkan

        # Before sapien makes its Vulkan instance: the layer lets it create its device on lavapipe.
        layer = ms2_vulkan.enable_layer()
        problem = ms2_vulkan.vulkan_problem()
        if problem:
            raise EnvUnavailable(ms2_vulkan.vulkan_failure_message(problem, layer))
        try:
            import mani_skill2.envs  # noqa: F401 - registers the envs
        except Exception as e:  # noqa: BLE001
            raise EnvUnavailable(maniskill2_missing_message(spec, f"importing it failed ({type(e).__name__}: {e})")) from None
        self.spec = spec
        kwargs: dict[str, Any] = dict(obs_mode="state")
        if spec.env_id in MANISKILL2_ASSETS:
            try:
                models = ms2_assets.models_for(spec.env_id)
            except ms2_assets.AssetsMissing as e:
                raise EnvUnavailable(maniskill2_assets_message(spec, e)) from None
            if models.written:  # once per cache; later runs are silent, their reports still say so
                print(f"note: no PartNet-Mobility models for {spec.env_id} under {ms2_assets.asset_dir()}/: using the "
                      f"project's {models.label}, written once to {models.root}", file=sys.stderr, flush=True)
            kwargs.update(models.env_kwargs)
            self.assets = models.label
        if spec.control_mode:
            kwargs["control_mode"] = spec.control_mode
        if spec.max_episode_steps > 0:
            kwargs["max_episode_steps"] = spec.max_episode_steps
        try:
            self._env = gym.make(spec.env_id, **kwargs)
            self._env.reset(seed=0)
        except Exception as e:  # noqa: BLE001
            if _looks_like_vulkan_error(e) or "ExtensionNotPresent" in str(e):
                raise EnvUnavailable(ms2_vulkan.vulkan_failure_message(e, layer)) from None
            raise EnvUnavailable(f"ManiSkill2 cannot make {spec.env_id!r}: {type(e).__name__}: {e}") from None
        u = self._env.unwrapped
        self.control_hz = float(getattr(u, "control_freq", None) or getattr(u, "_control_freq", None) or MANISKILL_HZ)
        self.control_mode = getattr(u, "control_mode", None) or spec.control_mode
        self.max_episode_steps = spec.max_episode_steps or int(getattr(self._env.spec, "max_episode_steps", None) or 200)
        self.obs_dim = int(np.prod(self._env.observation_space.shape))
        self.action_dim = int(np.prod(self._env.action_space.shape))
        self.action_low = np.asarray(self._env.action_space.low, np.float32).reshape(-1)
        self.action_high = np.asarray(self._env.action_space.high, np.float32).reshape(-1)

    @property
    def unwrapped(self) -> Any:
        """The ManiSkill2 env itself (the scripted experts read its state)."""
        return self._env.unwrapped

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self._env.reset(seed=int(seed))
        return _to_numpy(obs).astype(np.float32).reshape(-1)

    def step(self, action: np.ndarray) -> StepOut:
        obs, r, term, trunc, info = self._env.step(self.clip(action))
        return StepOut(
            _to_numpy(obs).astype(np.float32).reshape(-1), _scalar(r), _flag(term), _flag(trunc), bool(info.get("success", False)),
            phase_flags(info),
        )

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        from rnrdp_sim.ms2_assets import STANDIN_LABEL

        if self.assets == STANDIN_LABEL:
            # Every table, plot title and report built from this says so.
            d["name"] = f"{d['name']} (stand-in assets)"
        if self.assets:
            d["assets"] = self.assets
        return d

    def close(self) -> None:
        self._env.close()


_FAMILIES = {"adroit": AdroitEnv, "maniskill3": ManiSkill3Env, "maniskill2": ManiSkill2Env}


def _check_adroit(spec: EnvSpec) -> None:
    missing = [m for m in ("gymnasium", "gymnasium_robotics", "mujoco") if _missing_module(m)]
    if missing:
        raise EnvUnavailable(
            f"{spec.name} ({spec.env_id}) runs on gymnasium-robotics, but {', '.join(missing)} "
            "is not installed. Install the Adroit extra: pip install -e '.[adroit]' "
            "(gymnasium, gymnasium-robotics, mujoco; pip only, no system packages)."
        )


def _check_maniskill3(spec: EnvSpec) -> None:
    missing = [m for m in ("mani_skill", "sapien") if _missing_module(m)]
    if missing:
        raise EnvUnavailable(
            f"{spec.name} ({spec.env_id}) runs on ManiSkill3, but {', '.join(missing)} is not installed. "
            "Install the ManiSkill extra: pip install -e '.[maniskill]' (mani-skill==3.0.1, sapien 3), "
            "and a Vulkan driver (scripts/setup.sh installs Mesa 25 lavapipe)."
        )


def _check_maniskill2(spec: EnvSpec) -> None:
    if _missing_module("mani_skill2"):
        raise EnvUnavailable(maniskill2_missing_message(spec, "mani_skill2 is not installed in this environment"))


def check_available(spec: EnvSpec) -> None:
    """Cheap check (no simulator built) that the env's simulator is installed.

    Missing rendering devices and assets are found when the env is made.
    """
    {"adroit": _check_adroit, "maniskill3": _check_maniskill3, "maniskill2": _check_maniskill2}[spec.family](spec)


def make_env(spec: EnvSpec) -> SimEnv:
    """A live env for ``spec``; raises :class:`EnvUnavailable` with instructions when it cannot be made."""
    return _FAMILIES[spec.family](spec)
