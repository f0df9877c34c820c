"""Server settings and the ``--ckpt`` model-spec syntax.

Model specs
===========

Each ``--ckpt`` takes ``[NAME=]PATH[:SAMPLER]``:

* ``PATH`` -- a checkpoint written by :func:`rnrdp.checkpoint.save_checkpoint`.
* ``NAME`` -- the model name clients use (``[A-Za-z0-9_.-]``, at most 64 chars).  Without
  it the name comes from the checkpoint: ``<task>-rnrdp`` for RNR-DP and
  ``<task>-dp-<sampler>`` for Diffusion Policy, lowercased (``relocate-rnrdp``,
  ``relocate-dp-ddim8``).
* ``SAMPLER`` -- Diffusion Policy checkpoints only: ``ddpm`` (all train steps) or
  ``ddimN`` (DDIM with ``N`` steps, e.g. ``ddim8``).  Without it the checkpoint is served
  once per sampler of ``--dp-samplers`` (default ``ddim8``), so one checkpoint can be
  served as several models side by side::

      rnrdp-serve --ckpt dp.pt --dp-samplers ddpm,ddim8        # pushcube-dp-ddpm, pushcube-dp-ddim8
      rnrdp-serve --ckpt fast=dp.pt:ddim8 --ckpt slow=dp.pt:ddpm

  An explicit ``NAME`` names exactly one model, so ``NAME=PATH`` of a DP checkpoint
  needs a single sampler (from ``:SAMPLER`` or a one-entry ``--dp-samplers``).

A checkpoint file is loaded once however many models it serves.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from rnrdp_client.protocol import valid_name
from rnrdp_client.replicas import valid_replica_id

_SAMPLER_RE = re.compile(r"^(ddpm|ddim(\d+))$")


class SpecError(ValueError):
    pass


@dataclass(frozen=True)
class Sampler:
    kind: str  # "ddpm" | "ddim"
    steps: int | None = None  # DDIM steps

    @property
    def suffix(self) -> str:
        return "ddpm" if self.kind == "ddpm" else f"ddim{self.steps}"

    def policy_kwargs(self) -> dict:
        if self.kind == "ddpm":
            return {"sampler": "ddpm"}
        return {"sampler": "ddim", "num_inference_steps": self.steps}


def parse_sampler(s: str) -> Sampler:
    m = _SAMPLER_RE.match(s.strip().lower())
    if not m:
        raise SpecError(f"unknown sampler {s!r}: expected 'ddpm' or 'ddimN' (e.g. ddim8)")
    if m.group(1) == "ddpm":
        return Sampler("ddpm")
    n = int(m.group(2))
    if n < 1:
        raise SpecError(f"sampler {s!r}: DDIM needs at least 1 step")
    return Sampler("ddim", n)


def parse_samplers(s: str) -> list[Sampler]:
    out = [parse_sampler(x) for x in s.split(",") if x.strip()]
    if not out:
        raise SpecError("--dp-samplers needs at least one sampler")
    if len({x.suffix for x in out}) != len(out):
        raise SpecError(f"--dp-samplers {s!r} lists a sampler twice")
    return out


def parse_action_horizons(s: str | None) -> list[int] | None:
    """``--dp-action-horizon``: comma-separated ``T_a`` values (ints >= 1), or ``None``
    (every DP checkpoint executes its own ``T_a``)."""
    if s is None:
        return None
    parts = [x.strip() for x in s.split(",") if x.strip()]
    if not parts or not all(x.isdigit() and int(x) >= 1 for x in parts):
        raise SpecError(f"--dp-action-horizon expects ints >= 1 separated by commas (e.g. 8 or 1,8), got {s!r}")
    out = [int(x) for x in parts]
    if len(set(out)) != len(out):
        raise SpecError(f"--dp-action-horizon {s!r} lists a value twice")
    return out


@dataclass(frozen=True)
class CkptSpec:
    path: str
    name: str | None = None
    sampler: Sampler | None = None


def parse_ckpt_spec(spec: str) -> CkptSpec:
    """``[NAME=]PATH[:SAMPLER]`` (see the module docstring)."""
    spec = spec.strip()
    if not spec:
        raise SpecError("empty --ckpt")
    name = None
    if "=" in spec:
        name, spec = spec.split("=", 1)
        if not valid_name(name):
            raise SpecError(f"model name {name!r} must match [A-Za-z0-9_.-]{{1,64}}")
    sampler = None
    if ":" in spec:
        head, tail = spec.rsplit(":", 1)
        if _SAMPLER_RE.match(tail.lower()):
            spec, sampler = head, parse_sampler(tail)
    if not spec:
        raise SpecError("--ckpt has no path")
    return CkptSpec(path=spec, name=name, sampler=sampler)


def default_name(
    task: str, kind: str, sampler: Sampler | None, action_horizon: int | None = None, obs_mode: str = "state"
) -> str:
    """``<task>[-<obs mode>]-<kind>[-<sampler>][-ta<T_a>]``; the obs mode (``rgb``, ``rgbd``,
    ``depth``) only for a visual checkpoint, so a camera policy and its task's state policy
    get different names, as the shipped files do (``door-rgb-rnrdp``); ``action_horizon``
    only when it is not the checkpoint's own."""
    base = re.sub(r"[^a-z0-9_.\-]+", "-", (task or "custom").lower()).strip("-") or "custom"
    if obs_mode != "state":
        base = f"{base}-{obs_mode}"
    name = f"{base}-{kind}" if sampler is None else f"{base}-{kind}-{sampler.suffix}"
    if action_horizon is not None:
        name += f"-ta{action_horizon}"
    return name[:64]


@dataclass(frozen=True)
class ServeConfig:
    """Limits and batching knobs (the CLI flags of the same names)."""

    max_batch: int = 32  # sessions in one forward
    max_wait_ms: float = 2.0  # how long an idle worker waits for the rest of a batch, at least
    max_wait_frac: float = 0.15  # ... or this fraction of the last forward's time, if longer
    max_sessions: int = 10_000
    max_sessions_per_key: int | None = None  # sessions one API key (or, open, everyone) may hold
    session_ttl_s: float = 600.0  # idle sessions are evicted after this long
    max_body_bytes: int = 4 * 1024 * 1024  # HTTP bodies and Zenoh payloads
    body_timeout_s: float = 10.0  # an HTTP body must arrive within this long
    debug_forward_delay_ms: float = 0.0  # test hook: sleep inside every forward
    max_tombstones: int = 100_000  # evicted ids remembered (their acts get 410)
    fast_path: bool = True  # serve POST /session/{id}/act below FastAPI (same behaviour)
    shards: int = 1  # CPU: a big forward is split into up to this many parallel shards
    min_shard: int = 4  # sessions per shard, at least
    inline: bool = True  # a lone session's one-NFE act runs on the transport thread that got it
    replica_id: str = ""  # this server among replicas (rnrdp_server.replica); "" = a unique default

    def __post_init__(self) -> None:
        problems = []
        if self.max_batch < 1:
            problems.append(f"max_batch={self.max_batch} (>= 1)")
        if self.max_wait_ms < 0:
            problems.append(f"max_wait_ms={self.max_wait_ms} (>= 0)")
        if not 0 <= self.max_wait_frac <= 1:
            problems.append(f"max_wait_frac={self.max_wait_frac} (in [0, 1])")
        if self.max_sessions < 1:
            problems.append(f"max_sessions={self.max_sessions} (>= 1)")
        if self.max_sessions_per_key is not None and self.max_sessions_per_key < 1:
            problems.append(f"max_sessions_per_key={self.max_sessions_per_key} (>= 1)")
        if self.body_timeout_s <= 0:
            problems.append(f"body_timeout_s={self.body_timeout_s} (> 0)")
        if self.session_ttl_s <= 0:
            problems.append(f"session_ttl_s={self.session_ttl_s} (> 0)")
        if self.max_body_bytes < 64:
            problems.append(f"max_body_bytes={self.max_body_bytes} (>= 64)")
        if self.shards < 1:
            problems.append(f"shards={self.shards} (>= 1)")
        if self.min_shard < 1:
            problems.append(f"min_shard={self.min_shard} (>= 1)")
        if self.replica_id and not valid_replica_id(self.replica_id):
            problems.append(f"replica_id={self.replica_id!r} ([A-Za-z0-9_-], at most 64 chars)")
        if self.debug_forward_delay_ms < 0:
            problems.append(f"debug_forward_delay_ms={self.debug_forward_delay_ms} (>= 0)")
        if problems:
            raise ValueError("invalid server settings: " + "; ".join(problems))
