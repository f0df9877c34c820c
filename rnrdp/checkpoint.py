"""Checkpoints: EMA weights, the full config, normaliser stats and provenance, in one of two forms.

* **A folder** (what a path without ``.pt`` gets): ``model.safetensors`` (the weights, read
  with :func:`safetensors.torch.load_file`), ``config.json`` (the policy config, the training
  config and the normaliser stats as plain JSON lists, with the weights file's sha256) and
  ``provenance.json``.  Nothing in it is unpickled.  It is written to a temporary folder beside
  it and renamed into place, so a reader never meets a half-written one.
* **A ``.pt`` file** (the older form, still written for a ``.pt`` path): a ``torch.save``
  archive holding only tensors, strings and numbers, always read with
  ``torch.load(weights_only=True)``, which refuses any pickled object outside that set.

:func:`load_checkpoint` takes either and returns the same :class:`Checkpoint`;
``rnrdp-export OLD.pt OUT/`` (:mod:`rnrdp.export`) converts a file to a folder.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from rnrdp.config import ConfigError, PolicyConfig
from rnrdp.normalizer import MinMaxNormalizer

FORMAT = "rnrdp-checkpoint"
VERSION = 2
# Version 2 adds the normalisers' range floor (``min_range``).  A version-1 reader would
# silently apply its pre-floor normalisation to floored stats, so a file with a floor says 2
# (old readers refuse it by name); a file without one still says 1 and loads everywhere.
SUPPORTED_VERSIONS = (1, 2)
_REQUIRED = ("format", "version", "config", "provenance", "weights", "obs_normalizer", "action_normalizer")
WEIGHTS_FILE, CONFIG_FILE, PROVENANCE_FILE = "model.safetensors", "config.json", "provenance.json"
FOLDER_FILES = (WEIGHTS_FILE, CONFIG_FILE, PROVENANCE_FILE)
_FOLDER_REQUIRED = ("format", "version", "policy", "obs_normalizer", "action_normalizer", "weights")
_STAT_DTYPES = ("float16", "bfloat16", "float32", "float64")


class CheckpointError(ValueError):
    pass


@dataclass(frozen=True)
class Checkpoint:
    config: PolicyConfig
    weights: dict[str, Tensor]
    obs_normalizer: MinMaxNormalizer
    action_normalizer: MinMaxNormalizer
    provenance: dict[str, Any]
    path: str | None = None


def atomic_torch_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a checkpoint is an ordinary file
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def file_version(ckpt: Checkpoint) -> int:
    """The oldest format version that holds ``ckpt`` faithfully."""
    floors = (ckpt.obs_normalizer.min_range, ckpt.action_normalizer.min_range)
    return VERSION if any(m is not None for m in floors) else 1


def writes_folder(path: str | Path) -> bool:
    """Whether :func:`save_checkpoint` writes the folder form at ``path``: an existing folder,
    or a new path not ending in ``.pt``.  An existing file keeps its form, so a run trained
    into a suffix-less file before folders existed continues into the same file."""
    p = Path(path)
    if p.is_dir():
        return True
    return not p.exists() and p.suffix != ".pt"


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """``ckpt`` at ``path``: a checkpoint folder, or a ``.pt`` file for a ``.pt`` path
    (:func:`writes_folder`)."""
    if writes_folder(path):
        save_checkpoint_folder(path, ckpt)
        return
    atomic_torch_save(
        {
            "format": FORMAT,
            "version": file_version(ckpt),
            "config": ckpt.config.to_json(),
            "provenance": json.dumps(ckpt.provenance, sort_keys=True),
            "weights": {k: v.detach().cpu().contiguous() for k, v in ckpt.weights.items()},
            "obs_normalizer": ckpt.obs_normalizer.state_dict(),
            "action_normalizer": ckpt.action_normalizer.state_dict(),
        },
        Path(path),
    )


def _stats_json(where: Path, n: MinMaxNormalizer, field: str) -> dict[str, Any]:
    for name in ("low", "high"):
        t = getattr(n, name)
        if not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{where}: {field}.{name} holds non-finite values; JSON stats must be finite numbers")
    # float32 (or float64) values are exactly representable as JSON's doubles: they come back bit-identical
    return {"low": n.low.tolist(), "high": n.high.tolist(), "dtype": str(n.low.dtype).removeprefix("torch."),
            "min_range": n.min_range}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _replaceable(path: Path) -> None:
    """CheckpointError unless ``path`` is absent or a folder holding only checkpoint files:
    replacing a folder removes what is in it."""
    if path.exists() and not path.is_dir():
        raise CheckpointError(f"{path}: is a file; a checkpoint folder cannot replace it (remove it or pick another path)")
    if path.is_dir():
        other = sorted(p.name for p in path.iterdir() if p.name not in FOLDER_FILES)
        if other:
            raise CheckpointError(f"{path}: holds files other than a checkpoint's ({', '.join(other[:3])}"
                                  f"{', ...' if len(other) > 3 else ''}); not replacing it")


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    platform or file system cannot."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def save_checkpoint_folder(path: str | Path, ckpt: Checkpoint) -> str:
    """``ckpt`` as a checkpoint folder at ``path`` (replacing an earlier checkpoint folder
    there); returns the sha256 of its ``model.safetensors``."""
    from safetensors.torch import save_file

    path = Path(path)
    prov = dict(ckpt.provenance)
    config: dict[str, Any] = {
        "format": FORMAT,
        "version": file_version(ckpt),
        "policy": ckpt.config.to_dict(),
        "obs_normalizer": _stats_json(path, ckpt.obs_normalizer, "obs_normalizer"),
        "action_normalizer": _stats_json(path, ckpt.action_normalizer, "action_normalizer"),
    }
    if "train_config" in prov:  # the training config is config; the rest is where it came from
        config["training"] = prov.pop("train_config")
    # clones: safetensors refuses tensors that share storage, which a state dict may hand over
    weights = {k: v.detach().cpu().contiguous().clone() for k, v in ckpt.weights.items()}
    _replaceable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    old = tmp.with_name(tmp.name + ".old")
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; a checkpoint is an ordinary folder
        save_file(weights, tmp / WEIGHTS_FILE, metadata={"format": "pt"})
        os.chmod(tmp / WEIGHTS_FILE, 0o666 & ~umask)  # safetensors writes 0600
        digest = _sha256(tmp / WEIGHTS_FILE)
        config["weights"] = {"file": WEIGHTS_FILE, "sha256": digest, "tensors": len(weights)}
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=1, sort_keys=True, allow_nan=False) + "\n")
        (tmp / PROVENANCE_FILE).write_text(json.dumps(prov, indent=1, sort_keys=True) + "\n")
        if not path.is_dir():
            os.rename(tmp, path)
        elif not _exchange(tmp, path):  # swapped: tmp holds the old folder, removed below
            os.rename(path, old)  # no atomic swap here: the folder is absent between these two renames
            os.rename(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
    return digest


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing (a checkpoint folder holds {', '.join(FOLDER_FILES)})")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CheckpointError(f"{path}: not readable JSON: {e}") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    return raw


def _stats_from_json(where: Path, field: str, d: Any, dim: int, dim_name: str) -> MinMaxNormalizer:
    if not isinstance(d, dict):
        raise CheckpointError(f"{where}: {field} must be an object with low, high, dtype and min_range")
    missing = [k for k in ("low", "high", "dtype") if k not in d]
    if missing:
        raise CheckpointError(f"{where}: {field} is missing {missing}")
    if d["dtype"] not in _STAT_DTYPES:
        raise CheckpointError(f"{where}: {field}.dtype {d['dtype']!r} is not one of {', '.join(_STAT_DTYPES)}")
    vals = {}
    for name in ("low", "high"):
        v = d[name]
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise CheckpointError(f"{where}: {field}.{name} must be a list of numbers")
        if len(v) != dim:
            raise CheckpointError(f"{where}: {field}.{name} has {len(v)} values, the config's {dim_name} is {dim}")
        if not all(math.isfinite(x) for x in v):
            raise CheckpointError(f"{where}: {field}.{name} holds a non-finite value")
        vals[name] = torch.tensor(v, dtype=getattr(torch, d["dtype"])).to(torch.float32)
    m = d.get("min_range")
    if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float))):
        raise CheckpointError(f"{where}: {field}.min_range must be a number or null, got {m!r}")
    try:
        return MinMaxNormalizer(vals["low"], vals["high"], min_range=None if m is None else float(m))
    except ValueError as e:
        raise CheckpointError(f"{where}: {field}.min_range: {e}") from None


def _load_folder(path: Path) -> Checkpoint:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    cpath = path / CONFIG_FILE
    raw = _read_json(cpath)
    _check_header(cpath, raw, _FOLDER_REQUIRED)
    if not isinstance(raw["policy"], dict):
        raise CheckpointError(f"{cpath}: policy must be an object of PolicyConfig fields")
    try:
        cfg = PolicyConfig.from_dict(raw["policy"])
    except (ConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"{cpath}: bad policy config: {e}") from None
    obs_n = _stats_from_json(cpath, "obs_normalizer", raw["obs_normalizer"], cfg.obs_dim, "obs_dim")
    act_n = _stats_from_json(cpath, "action_normalizer", raw["action_normalizer"], cfg.action_dim, "action_dim")
    provenance = _read_json(path / PROVENANCE_FILE)
    if "training" in raw:
        provenance["train_config"] = raw["training"]
    wpath = path / WEIGHTS_FILE
    if not wpath.is_file():
        raise CheckpointError(f"{wpath}: missing (a checkpoint folder holds {', '.join(FOLDER_FILES)})")
    try:
        weights = load_file(wpath, device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{wpath}: not a readable safetensors file: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    want = raw["weights"].get("sha256") if isinstance(raw["weights"], dict) else None
    if not isinstance(want, str):
        raise CheckpointError(f"{cpath}: weights.sha256 must be the hex digest of {WEIGHTS_FILE}")
    got = _sha256(wpath)  # a weights file copied in from another folder would pair with the wrong stats
    if got != want:
        raise CheckpointError(f"{wpath}: sha256 {got[:16]}... differs from config.json's weights.sha256 "
                              f"{want[:16]}... (a file replaced or damaged after the folder was written)")
    return Checkpoint(cfg, weights, obs_n, act_n, provenance, str(path))


def _check_header(where: Path, raw: Any, required) -> None:
    """The format marker, the keys ``required`` and a supported version, or CheckpointError."""
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{where}: not an rnrdp checkpoint (missing format={FORMAT!r} marker)")
    missing = [k for k in required if k not in raw]
    if missing:
        raise CheckpointError(f"{where}: checkpoint is missing keys {missing}")
    if raw["version"] not in SUPPORTED_VERSIONS:
        raise CheckpointError(
            f"{where}: checkpoint version {raw['version']} is not supported (expected one of {SUPPORTED_VERSIONS})"
        )


def load_checkpoint(path: str | Path) -> Checkpoint:
    """The checkpoint at ``path``, a folder or a ``.pt`` file; CheckpointError naming the
    file (and field) for anything missing, unreadable or inconsistent."""
    path = Path(path)
    if path.suffix == ".pt" and not path.exists() and path.with_suffix("").is_dir():
        path = path.with_suffix("")  # X.pt converted to the folder X/: older commands keep working
    if path.is_dir():
        return _load_folder(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file or folder")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to parse means a bad file
        raise CheckpointError(
            f"{path}: not a readable rnrdp checkpoint (truncated, corrupt, or contains non-tensor objects): "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        ) from None
    _check_header(path, raw, _REQUIRED)
    try:
        cfg = PolicyConfig.from_dict(json.loads(raw["config"]))
        provenance = json.loads(raw["provenance"])
    except (ConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad config in checkpoint: {e}") from None
    try:
        obs_n = MinMaxNormalizer.from_state_dict(raw["obs_normalizer"])
        act_n = MinMaxNormalizer.from_state_dict(raw["action_normalizer"])
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise CheckpointError(f"{path}: bad normalizer stats in checkpoint: {e}") from None
    weights = raw["weights"]
    if not isinstance(weights, dict) or not all(isinstance(v, Tensor) for v in weights.values()):
        raise CheckpointError(f"{path}: 'weights' must be a dict of tensors")
    return Checkpoint(cfg, weights, obs_n, act_n, provenance, str(path))


def build_policy(ckpt: Checkpoint, device: str | torch.device = "cpu", compile: bool = True, **policy_kwargs: Any):
    """A ready :class:`RelayPolicy`, :class:`DiffusionPolicy` or :class:`StreamingPolicy` from a loaded checkpoint.

    ``compile``: run forwards through the network's frozen TorchScript graph
    (:meth:`rnrdp.policy.Policy.compile_for_inference`; same results, faster).
    ``policy_kwargs``: ``init`` for RNR-DP; ``sampler`` and ``num_inference_steps`` for DP
    (and for SDP, whose ``num_inference_steps`` are per plan, CP, whose sampler is ``cm``, and
    DP-EDM, whose sampler is ``heun`` with ``num_inference_steps`` Heun steps).
    ``execution``: ``"sync"`` (default); ``"pipelined"`` (:mod:`rnrdp.relay_pipelined`) or
    ``"lookahead"`` (:mod:`rnrdp.relay_lookahead`, with ``lookahead``) or ``"pipelined-lookahead"``
    (both) for RNR-DP; ``"async"`` or ``"rtc"`` for DP (:mod:`rnrdp.dp_async`, with ``delay_steps``,
    ``overlap``, ``beta``).
    """
    from rnrdp.policy import build_model

    execution = policy_kwargs.pop("execution", "sync")
    cls = policy_class(ckpt.config.kind, execution)
    if cls.__name__ == "AsyncDiffusionPolicy":
        policy_kwargs["mode"] = execution

    model = build_model(ckpt.config)
    try:
        model.load_state_dict(ckpt.weights, strict=True)
    except RuntimeError as e:
        where = Path(ckpt.path) / WEIGHTS_FILE if ckpt.path and Path(ckpt.path).is_dir() else ckpt.path
        why = weights_misfit(model.state_dict(), ckpt.weights) or str(e).splitlines()[0]
        raise CheckpointError(f"{where}: weights do not fit the config: {why}") from None
    try:
        pol = cls(ckpt.config, model, ckpt.obs_normalizer, ckpt.action_normalizer, device=device, **policy_kwargs)
    except ValueError as e:
        raise CheckpointError(f"{ckpt.path}: {e}") from None
    if compile:
        pol.compile_for_inference()
    return pol


def weights_misfit(want: dict[str, Tensor], have: dict[str, Tensor]) -> str | None:
    """What keeps ``have`` from loading into a network whose state dict is ``want``, in one
    line (the first differing shape, or the missing / unexpected names); None if it fits."""
    shapes = [k for k in want if k in have and tuple(want[k].shape) != tuple(have[k].shape)]
    if shapes:
        k = shapes[0]
        more = f" (and {len(shapes) - 1} more tensors)" if len(shapes) > 1 else ""
        return f"tensor {k!r} has shape {tuple(have[k].shape)}, the config's network has {tuple(want[k].shape)}{more}"
    missing, extra = [k for k in want if k not in have], [k for k in have if k not in want]
    parts = [f"{label} {len(ks)} tensors ({', '.join(ks[:2])}{', ...' if len(ks) > 2 else ''})"
             for label, ks in (("missing", missing), ("unexpected", extra)) if ks]
    return "; ".join(parts) or None


EXECUTIONS = {"rnrdp": ("sync", "pipelined", "lookahead", "pipelined-lookahead"), "dp": ("sync", "async", "rtc"), "sdp": ("sync",), "cp": ("sync",),
              "edm": ("sync",)}


def policy_class(kind: str, execution: str = "sync") -> type:
    """The policy class of a checkpoint ``kind`` executed as ``execution``; ValueError
    naming the choices for a pair that does not exist (``async`` on RNR-DP)."""
    if execution not in EXECUTIONS.get(kind, ()):
        raise ValueError(f"execution {execution!r} does not apply to a {kind} checkpoint; choose from "
                         f"{', '.join(EXECUTIONS.get(kind, ()))}")
    if kind == "rnrdp":
        from rnrdp.relay import RelayPolicy
        from rnrdp.relay_lookahead import LookaheadRelayPolicy
        from rnrdp.relay_pipelined import PipelinedLookaheadRelayPolicy, PipelinedRelayPolicy

        return {"pipelined": PipelinedRelayPolicy, "lookahead": LookaheadRelayPolicy,
                "pipelined-lookahead": PipelinedLookaheadRelayPolicy}.get(execution, RelayPolicy)
    if kind == "sdp":
        from rnrdp.sdp import StreamingPolicy

        return StreamingPolicy
    if kind == "cp":
        from rnrdp.cp import ConsistencyPolicy

        return ConsistencyPolicy
    if kind == "edm":
        from rnrdp.edm import EDMPolicy

        return EDMPolicy
    from rnrdp.dp import DiffusionPolicy
    from rnrdp.dp_async import AsyncDiffusionPolicy

    return DiffusionPolicy if execution == "sync" else AsyncDiffusionPolicy


def load_policy(path: str | Path, device: str | torch.device = "cpu", compile: bool = True, **policy_kwargs: Any):
    return build_policy(load_checkpoint(path), device=device, compile=compile, **policy_kwargs)
