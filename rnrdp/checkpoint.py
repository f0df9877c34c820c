"""Checkpoints: one file with EMA weights, the full config, normaliser stats and provenance.

The file is a ``torch.save`` archive holding only tensors, strings and numbers, and is
always read with ``torch.load(weights_only=True)``: loading never unpickles code.  Config
and provenance travel as JSON strings so they can be inspected without torch.
"""

from __future__ import annotations

import json
import os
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


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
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


def load_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to parse means a bad file
        raise CheckpointError(
            f"{path}: not a readable rnrdp checkpoint (truncated, corrupt, or contains non-tensor objects): "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        ) from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an rnrdp checkpoint (missing format={FORMAT!r} marker)")
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise CheckpointError(f"{path}: checkpoint is missing keys {missing}")
    if raw["version"] not in SUPPORTED_VERSIONS:
        raise CheckpointError(
            f"{path}: checkpoint version {raw['version']} is not supported (expected one of {SUPPORTED_VERSIONS})"
        )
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
    """A ready :class:`RelayPolicy` or :class:`DiffusionPolicy` from a loaded checkpoint.

    ``compile``: run forwards through the network's frozen TorchScript graph
    (:meth:`rnrdp.policy.Policy.compile_for_inference`; same results, faster).
    ``policy_kwargs``: ``init`` for RNR-DP; ``sampler`` and ``num_inference_steps`` for DP.
    """
    from rnrdp.dp import DiffusionPolicy
    from rnrdp.policy import build_model
    from rnrdp.relay import RelayPolicy

    model = build_model(ckpt.config)
    try:
        model.load_state_dict(ckpt.weights, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{ckpt.path}: weights do not fit the config: {str(e).splitlines()[0]}") from None
    cls = RelayPolicy if ckpt.config.kind == "rnrdp" else DiffusionPolicy
    try:
        pol = cls(ckpt.config, model, ckpt.obs_normalizer, ckpt.action_normalizer, device=device, **policy_kwargs)
    except ValueError as e:
        raise CheckpointError(f"{ckpt.path}: {e}") from None
    if compile:
        pol.compile_for_inference()
    return pol


def load_policy(path: str | Path, device: str | torch.device = "cpu", compile: bool = True, **policy_kwargs: Any):
    return build_policy(load_checkpoint(path), device=device, compile=compile, **policy_kwargs)
