"""Checks of decoded request messages; every problem becomes an :class:`ApiError` naming it.

Nothing here touches a session: a refused request changes no state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from rnrdp_server.errors import ApiError

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
_NUMERIC = set("biuf")
_F32 = np.dtype(np.float32)
# Observation values beyond this are refused: far past any sensor's range, and where a
# network's float32 arithmetic starts to overflow (about 1e20 on the shipped sizes: the
# action comes out NaN and the session's buffer with it).
OBS_ABS_MAX = 1e9

ACT_FIELDS = {"obs", "model", "seed", "create"}
CREATE_FIELDS = {"obs", "model", "seed", "session_id"}
RESET_FIELDS = {"obs", "seed"}


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ is several times slower, on every act
class ActRequest:
    obs: Any
    model: str | None = None
    seed: int | None = None
    create: bool = True


@dataclass(frozen=True)
class CreateRequest:
    obs: Any = None
    model: str | None = None
    seed: int | None = None
    session_id: str | None = None


@dataclass(frozen=True)
class ResetRequest:
    obs: Any = None
    seed: int | None = None


def _as_map(msg: Any, allowed: set[str], what: str, empty_ok: bool) -> dict:
    if msg is None and empty_ok:
        return {}
    if not isinstance(msg, dict):
        raise ApiError("malformed_body", f"{what} body must be a map (msgpack map / JSON object), got {type(msg).__name__}")
    bad_keys = [k for k in msg if not isinstance(k, str)]
    if bad_keys:
        raise ApiError("invalid_request", f"{what} body has non-string keys {bad_keys[:3]!r}")
    unknown = sorted(set(msg) - allowed)
    if unknown:
        raise ApiError("invalid_request", f"{what} body has unknown field(s) {unknown}; allowed: {sorted(allowed)}")
    return msg


def _seed(v: Any) -> int | None:
    if v is None:
        return None
    if isinstance(v, float) and v.is_integer():
        v = int(v)  # JSON Schema's integer includes 7.0, and JSON writers may send it so
    if not isinstance(v, int) or isinstance(v, bool):
        what = repr(v) if isinstance(v, float) else type(v).__name__
        raise ApiError("invalid_request", f"'seed' must be an integer, got {what}")
    if not _INT64_MIN <= v <= _INT64_MAX:
        raise ApiError("invalid_request", f"'seed' {v} does not fit in a signed 64-bit integer")
    return v


def _model(v: Any) -> str | None:
    if v is None or isinstance(v, str):
        return v
    raise ApiError("invalid_request", f"'model' must be a string, got {type(v).__name__}")


def _sid(v: Any) -> str | None:
    if v is None or isinstance(v, str):
        return v
    raise ApiError("invalid_request", f"'session_id' must be a string, got {type(v).__name__}")


def parse_act(msg: Any) -> ActRequest:
    # a map whose keys are all known fields has only string keys: one set operation
    m = msg if type(msg) is dict and msg.keys() <= ACT_FIELDS else _as_map(msg, ACT_FIELDS, "act", empty_ok=False)
    if "obs" not in m:
        raise ApiError("invalid_request", "act body needs 'obs' (the newest observation)")
    create = m.get("create", True)
    if not isinstance(create, bool):
        raise ApiError("invalid_request", f"'create' must be a boolean, got {type(create).__name__}")
    return ActRequest(obs=m["obs"], model=_model(m.get("model")), seed=_seed(m.get("seed")), create=create)


def parse_create(msg: Any) -> CreateRequest:
    m = _as_map(msg, CREATE_FIELDS, "create", empty_ok=True)
    return CreateRequest(obs=m.get("obs"), model=_model(m.get("model")), seed=_seed(m.get("seed")), session_id=_sid(m.get("session_id")))


def parse_reset(msg: Any) -> ResetRequest:
    m = _as_map(msg, RESET_FIELDS, "reset", empty_ok=True)
    return ResetRequest(obs=m.get("obs"), seed=_seed(m.get("seed")))


def check_obs(obs: Any, obs_dim: int) -> np.ndarray:
    """The state vector of ``obs`` as float32 ``(obs_dim,)``.

    ``obs`` is an ndarray, a list of numbers, or a map of named arrays holding ``"state"``
    (camera images and other keys are accepted for forward compatibility and ignored
    by state policies; a visual policy's obs goes through :func:`check_visual_obs`).
    """
    if isinstance(obs, dict):
        if "state" not in obs:
            keys = sorted(map(str, obs))
            raise ApiError("invalid_obs", f"obs map needs a 'state' entry (got keys {keys})")
        for k, v in obs.items():
            if k != "state" and not isinstance(v, (np.ndarray, list)):
                raise ApiError("invalid_obs", f"obs[{k!r}] must be an array, got {type(v).__name__}")
        return check_obs(obs["state"], obs_dim)
    if type(obs) is np.ndarray and obs.dtype == _F32 and obs.shape == (obs_dim,):
        # The per-act fast path (what every client sends): two cheap numpy calls instead
        # of several ufuncs, each of which costs tens of microseconds with caches cold
        # after a forward.  The (double) sum of float32 values cannot overflow, so it is
        # finite exactly when every element is (min/max alone would let a NaN through).
        v = obs.tolist()
        if math.isfinite(sum(v)) and -OBS_ABS_MAX <= min(v) and max(v) <= OBS_ABS_MAX:
            return obs.copy()  # writable: the decoded array is a view on the message bytes
    if isinstance(obs, np.ndarray):
        a = obs
    elif isinstance(obs, list):
        if any(type(x) is bool for x in obs):  # numpy would take True as 1.0; the schema says numbers
            raise ApiError("invalid_obs", "obs list holds booleans; expected numbers")
        try:
            a = np.asarray(obs)
        except (ValueError, TypeError):
            raise ApiError("invalid_obs", "obs list is ragged or not numeric") from None
        if a.dtype == object and all(type(x) in (int, float) for x in obs):
            try:  # ints beyond int64 (a JSON writer's 1e30 written out as an integer)
                a = np.asarray(obs, dtype=np.float64)
            except OverflowError:
                raise ApiError("invalid_obs", "obs holds an integer beyond float32's range") from None
        if a.dtype == object:
            raise ApiError("invalid_obs", "obs list is ragged or holds non-numbers")
    else:
        raise ApiError("invalid_obs", f"obs must be an array of {obs_dim} numbers, got {type(obs).__name__}")
    if a.dtype.kind not in _NUMERIC:
        raise ApiError("invalid_obs", f"obs has dtype {a.dtype} ({a.dtype.kind!r}); expected numbers")
    if a.shape != (obs_dim,):
        raise ApiError("invalid_obs", f"obs must have shape ({obs_dim},) (the model's obs_dim), got {tuple(a.shape)}")
    with np.errstate(over="ignore", invalid="ignore"):
        a32 = a.astype(np.float32)
    finite = np.isfinite(a32)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ApiError(
            "invalid_obs",
            f"obs holds NaN/Inf (or values beyond float32) at index {bad[:8].tolist()}{'...' if bad.size > 8 else ''}",
        )
    # before the cast (float32 rounds 1000000001 to 1e9), and both sides without np.abs,
    # which leaves an integer type's minimum negative (np.abs(int64 min) is int64 min)
    big = (a > OBS_ABS_MAX) | (a < -OBS_ABS_MAX)
    if big.any():
        bad = np.flatnonzero(big)
        raise ApiError(
            "invalid_obs", f"obs holds values beyond +-{OBS_ABS_MAX:g} at index {bad[:8].tolist()}{'...' if bad.size > 8 else ''}"
        )
    return a32


ImageSpec = dict[str, tuple[tuple[int, ...], np.dtype]]  # key -> ((H, W, C), dtype)
ObsCheck = Callable[[Any], "np.ndarray | dict[str, np.ndarray]"]


def obs_checker(obs_dim: int, images: ImageSpec) -> ObsCheck:
    """One served model's observation check, its shape bound once at load: the checked
    observation, or ApiError exactly as :func:`check_obs` / :func:`check_visual_obs`.

    A state policy's steady-state observation (a float32 ndarray of the model's shape)
    passes in the few C calls of :func:`check_obs`'s fast path with nothing looked up;
    every other one, and every refusal, goes through :func:`check_obs`."""
    if images:
        return lambda obs: check_visual_obs(obs, obs_dim, images)
    shape, lo, hi, isfinite = (obs_dim,), -OBS_ABS_MAX, OBS_ABS_MAX, math.isfinite

    def check(obs: Any) -> np.ndarray:
        if type(obs) is np.ndarray and obs.dtype == _F32 and obs.shape == shape:
            v = obs.tolist()  # the test of check_obs's fast path (its comment says why)
            if isfinite(sum(v)) and lo <= min(v) and max(v) <= hi:
                return obs.copy()
        return check_obs(obs, obs_dim)

    return check


def _describe(spec: ImageSpec) -> str:
    return ", ".join(f"{k!r} {shape} {dt}" for k, (shape, dt) in spec.items())


def check_visual_obs(obs: Any, obs_dim: int, images: ImageSpec) -> dict[str, np.ndarray]:
    """A visual policy's observation: ``{"state": float32 (obs_dim,), key: frame}`` with
    every camera of ``images`` and nothing else.

    Frames must be ndarrays (msgpack ``bin``, or the base64 ndarray map in JSON) of exactly
    the model's ``(H, W, C)`` and dtype: no resizing or casting, which would hide a
    camera set up differently from the one the policy was trained on.  Returned frames are
    private copies (a decoded array is a read-only view on the message), uint16 depth
    widened to int32 (torch has no uint16 arithmetic).
    """
    if not isinstance(obs, dict):
        raise ApiError(
            "invalid_obs",
            f"this model takes camera images: obs must be a map with 'state' ({obs_dim},) float32 and {_describe(images)}, "
            f"got {type(obs).__name__}",
        )
    missing = [k for k in images if k not in obs]
    if missing:
        k = missing[0]
        shape, dt = images[k]
        raise ApiError("invalid_obs", f"obs is missing camera image {k!r} (expected shape {shape} dtype {dt}); "
                                      f"missing {missing}")
    extra = sorted(str(k) for k in obs if k != "state" and k not in images)
    if extra:
        raise ApiError("invalid_obs", f"obs has unexpected key(s) {extra}; this model takes 'state' and {_describe(images)}")
    out = {"state": check_obs(obs, obs_dim)}
    for k, (shape, dt) in images.items():
        v = obs[k]
        if not isinstance(v, np.ndarray):
            raise ApiError("invalid_obs", f"obs[{k!r}] must be an ndarray of shape {shape} dtype {dt}, got {type(v).__name__}")
        if v.shape != shape or v.dtype != dt:
            raise ApiError(
                "invalid_obs",
                f"obs[{k!r}] must have shape {shape} dtype {dt}, got shape {tuple(v.shape)} dtype {v.dtype}",
            )
        out[k] = v.astype(np.int32) if dt == np.uint16 else v.copy()
    return out
