"""Server settings and the ``--ckpt`` model-spec syntax.

Model specs
===========

Each ``--ckpt`` takes ``[NAME=]PATH[:SAMPLER]``:

* ``PATH`` -- a checkpoint written by :func:`rnrdp.checkpoint.save_checkpoint`.
* ``NAME`` -- the model name clients use (``[A-Za-z0-9_.-]``, at most 64 chars).  Without
  it the name comes from the checkpoint: ``<task>-rnrdp`` for RNR-DP and
  ``<task>-dp-<sampler>`` for Diffusion Policy, lowercased (``relocate-rnrdp``,
  ``relocate-dp-ddim8``).
* ``SAMPLER`` -- Diffusion Policy (and Streaming Diffusion Policy) checkpoints: ``ddpm``
  (all train steps) or ``ddimN`` (DDIM with ``N`` steps, e.g. ``ddim8``); Consistency
  Policy checkpoints: ``cmN`` (an ``N``-step chain; without a sampler ``cm1`` and ``cm8``,
  ``relocate-cp-cm1`` and ``relocate-cp-cm8``); DP-EDM checkpoints: ``heunN`` (``N`` Heun
  steps, ``2N - 1`` NFEs a chunk; without a sampler ``heun80``, ``relocate-edm-heun80``).
  Each kind refuses the others' samplers.  Without it a DP checkpoint is served
  once per sampler of ``--dp-samplers`` (default ``ddim8``), so one checkpoint can be
  served as several models side by side::

      rnrdp-serve --ckpt dp.pt --dp-samplers ddpm,ddim8        # pushcube-dp-ddpm, pushcube-dp-ddim8
      rnrdp-serve --ckpt fast=dp.pt:ddim8 --ckpt slow=dp.pt:ddpm

  An explicit ``NAME`` names exactly one model, so ``NAME=PATH`` of a DP checkpoint
  needs a single sampler (from ``:SAMPLER`` or a one-entry ``--dp-samplers``).

A checkpoint file is loaded once however many models it serves.

Server settings
===============

:class:`ServerConfig` is the whole server in one frozen value: the engine
(:class:`ServeConfig`: batching, sessions, body limits), :class:`HttpConfig`,
:class:`ZenohConfig`, :class:`ModelsConfig` (the ``--ckpt`` specs, DP samplers and
``T_a``), device and precision.  ``rnrdp-serve`` builds it from argv
(:func:`rnrdp_server.cli.server_config`); tests build it directly::

    ServerConfig(models=ModelsConfig(["relocate.pt"]), http=HttpConfig("127.0.0.1:0"))

Every section checks itself when built: a bad value raises :class:`SpecError` (a
``ValueError``) naming the value and, where there is one, its flag.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from rnrdp_client.protocol import DEFAULT_PREFIX, valid_name
from rnrdp_client.replicas import valid_replica_id

_SAMPLER_RE = re.compile(r"^(?P<base>ddpm|(?P<kind>ddim|cm|heun)(?P<steps>\d+))(?:-(?P<execution>sync|async|rtc))?$")
CP_SAMPLERS = "cm1,cm8"  # a Consistency Policy given without a sampler: one step and the 8-step chain
EDM_SAMPLERS = "heun80"  # a DP-EDM checkpoint given without a sampler: the RNR-DP paper's 80 Heun steps
# the sampler families each checkpoint kind takes, and how an error names them
KIND_SAMPLERS = {"dp": ("ddpm", "ddim"), "sdp": ("ddpm", "ddim"), "cp": ("cm",), "edm": ("heun",)}
KIND_SAMPLERS_TEXT = {"dp": "ddpm or ddimN", "sdp": "ddpm or ddimN", "cp": "cmN (cm1, cm8)",
                      "edm": "heunN (heun80, heun8)"}
_SAMPLER_WORDS = {"ddim": "DDIM", "cm": "a consistency chain", "heun": "a Heun chain"}
DP_EXECUTIONS = ("sync", "async", "rtc")  # rnrdp.dp_async
RNRDP_EXECUTIONS = ("relay", "pipelined", "lookahead", "pipelined-lookahead")  # rnrdp.relay_pipelined, rnrdp.relay_lookahead ("relay": plain)
RNRDP_MODES_TEXT = "relay, pipelined, lookahead and/or pipelined-lookahead"


class SpecError(ValueError):
    pass


@dataclass(frozen=True)
class Sampler:
    kind: str  # "ddpm" | "ddim" | "cm" (a Consistency Policy's chain) | "heun" (DP-EDM's Heun steps)
    steps: int | None = None  # DDIM steps, or the chain's, or Heun steps
    execution: str = "sync"  # "sync" | "async" | "rtc" (rnrdp.dp_async)

    @property
    def suffix(self) -> str:
        base = "ddpm" if self.kind == "ddpm" else f"{self.kind}{self.steps}"
        return base if self.execution == "sync" else f"{base}-{self.execution}"

    def policy_kwargs(self) -> dict:
        kw = {"sampler": "ddpm"} if self.kind == "ddpm" else {"sampler": self.kind, "num_inference_steps": self.steps}
        if self.execution != "sync":
            kw["execution"] = self.execution
        return kw


def parse_sampler(s: str) -> Sampler:
    """``ddpm`` / ``ddimN``, optionally ``-async`` or ``-rtc`` (DP executed asynchronously,
    with real-time chunking: :mod:`rnrdp.dp_async`); ``cmN``, a Consistency Policy's
    ``N``-step chain (:mod:`rnrdp.cp`); ``heunN``, DP-EDM's ``N`` Heun steps (:mod:`rnrdp.edm`)."""
    m = _SAMPLER_RE.match(s.strip().lower())
    if not m:
        raise SpecError(f"unknown sampler {s!r}: expected 'ddpm' or 'ddimN' (e.g. ddim8), optionally with -async or -rtc "
                        "(ddim8-rtc), a Consistency Policy's 'cmN' (cm1, cm8) or DP-EDM's 'heunN' (heun80)")
    execution = m.group("execution") or "sync"
    if m.group("base") == "ddpm":
        return Sampler("ddpm", execution=execution)
    kind, n = m.group("kind"), int(m.group("steps"))
    if n < 1:
        raise SpecError(f"sampler {s!r}: {_SAMPLER_WORDS[kind]} needs at least 1 step")
    if kind == "cm" and execution != "sync":
        raise SpecError(f"sampler {s!r}: a Consistency Policy is served synchronously (cmN)")
    if kind == "heun" and execution != "sync":
        raise SpecError(f"sampler {s!r}: DP-EDM is served synchronously (heunN)")
    return Sampler(kind, n, execution)


def sampler_misfit(kind: str, sampler: Sampler) -> str | None:
    """What a checkpoint of ``kind`` (dp, sdp, cp, edm) takes, when ``sampler`` is not one of
    its samplers (``"heunN (heun80, heun8)"``); None when it is."""
    if sampler.kind in KIND_SAMPLERS.get(kind, ()):
        return None
    return KIND_SAMPLERS_TEXT.get(kind, "no sampler")


def parse_rnrdp_modes(s: str) -> list[str]:
    """``--rnrdp-modes``: any of :data:`RNRDP_EXECUTIONS`, comma-separated."""
    out = [x.strip().lower() for x in s.split(",") if x.strip()]
    bad = [x for x in out if x not in RNRDP_EXECUTIONS]
    if not out or bad:
        raise SpecError(f"--rnrdp-modes expects {RNRDP_MODES_TEXT} separated by commas, got {s!r}")
    if len(set(out)) != len(out):
        raise SpecError(f"--rnrdp-modes {s!r} lists a mode twice")
    return out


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
    rnrdp_mode: str | None = None  # RNR-DP checkpoints: one of RNRDP_EXECUTIONS (None: --rnrdp-modes)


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
    sampler = mode = None
    if ":" in spec:
        head, tail = spec.rsplit(":", 1)
        if _SAMPLER_RE.match(tail.lower()):
            spec, sampler = head, parse_sampler(tail)
        elif tail.lower() in RNRDP_EXECUTIONS:
            spec, mode = head, tail.lower()
    if not spec:
        raise SpecError("--ckpt has no path")
    return CkptSpec(path=spec, name=name, sampler=sampler, rnrdp_mode=mode)


def default_name(
    task: str, kind: str, sampler: Sampler | None, action_horizon: int | None = None, obs_mode: str = "state",
    stem: str | None = None,
) -> str:
    """``<task>[-<obs mode>]-<kind>[-<sampler>][-ta<T_a>]``; the obs mode (``rgb``, ``rgbd``,
    ``depth``) only for a visual checkpoint, so a camera policy and its task's state policy
    get different names, as the shipped files do (``door-rgb-rnrdp``); ``action_horizon``
    only when it is not the checkpoint's own.  ``stem`` (``NAME`` of a ``NAME=PATH`` that
    is served as several models) stands in for ``<task>[-<obs mode>]-<kind>``, so two files
    of one task can each be served with several samplers or ``T_a``."""
    if stem is None:
        base = re.sub(r"[^a-z0-9_.\-]+", "-", (task or "custom").lower()).strip("-") or "custom"
        if obs_mode != "state":
            base = f"{base}-{obs_mode}"
        stem = f"{base}-{kind}"
    name = stem if sampler is None else f"{stem}-{sampler.suffix}"
    if action_horizon is not None:
        name += f"-ta{action_horizon}"
    return name[:64]


MAX_ACTS_IN_FLIGHT = 64  # --acts-in-flight: a session's waiting acts are held in memory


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
    forward_delay_ms: float = 0.0  # benchmark knob: every forward takes this much longer (slower hardware)
    max_tombstones: int = 100_000  # evicted ids remembered (their acts get 410)
    fast_path: bool = True  # serve POST /session/{id}/act below FastAPI (same behaviour)
    shards: int = 1  # CPU: a big forward is split into up to this many parallel shards
    min_shard: int = 4  # sessions per shard, at least
    inline: bool = True  # a lone session's one-NFE act runs on the transport thread that got it
    replica_id: str = ""  # this server among replicas (rnrdp_server.replica); "" = a unique default
    state_dir: str | None = None  # sessions are written here on SIGTERM and restored at start (rnrdp_server.state_store)
    drain_timeout_s: float = 10.0  # on SIGTERM, how long the acts in flight may take to finish
    acts_in_flight: int = 1  # acts one session may have at the server at once (more wait their turn, in order)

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
        if self.forward_delay_ms < 0:
            problems.append(f"forward_delay_ms={self.forward_delay_ms} (>= 0)")
        if not (type(self.acts_in_flight) is int and 1 <= self.acts_in_flight <= MAX_ACTS_IN_FLIGHT):
            problems.append(f"acts_in_flight={self.acts_in_flight!r} (an int in [1, {MAX_ACTS_IN_FLIGHT}])")
        if not self.drain_timeout_s > 0:
            problems.append(f"drain_timeout_s={self.drain_timeout_s} (> 0)")
        if self.state_dir is not None and not str(self.state_dir).strip():
            problems.append(f"state_dir={self.state_dir!r} (a directory path)")
        if problems:
            raise ValueError("invalid server settings: " + "; ".join(problems))


# -- the whole server ----------------------------------------------------------------------
_DEVICE_RE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")
PRECISIONS = ("auto", "fp32", "bf16")
RUNTIMES = ("torch", "openvino", "onnxruntime")  # rnrdp.runtime.RUNTIMES, without importing torch here
INITS = ("ladder", "ladder-matched", "noise")
ZENOH_MODES = ("peer", "client", "router")
_KEY_EXPR_SPECIALS = set("*$?#")


def _fail(problems: list[str]) -> None:
    if problems:
        raise SpecError("; ".join(problems))


def parse_host_port(s: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6; an empty host is 127.0.0.1) -> (host, port)."""
    host, sep, port = s.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise SpecError(f"--http expects HOST:PORT, got {s!r}")
    return (host.strip("[]") or "127.0.0.1"), int(port)


@dataclass(frozen=True)
class HttpConfig:
    """The HTTP transport.  Its body limit and deadline are the engine's
    (``ServeConfig.max_body_bytes`` / ``body_timeout_s``), as they bound Zenoh payloads too."""

    bind: str | None = "127.0.0.1:8000"  # HOST:PORT (port 0: any free one); None: no HTTP
    access_log: bool = False  # log every request
    keep_alive_s: float = 75.0  # an idle keep-alive connection is closed after this long

    def __post_init__(self) -> None:
        problems = []
        if self.bind is not None:
            try:
                parse_host_port(self.bind)
            except SpecError as e:
                problems.append(str(e))
        if not self.keep_alive_s > 0:
            problems.append(f"http.keep_alive_s={self.keep_alive_s!r} (> 0)")
        _fail(problems)

    @property
    def enabled(self) -> bool:
        return self.bind is not None

    @property
    def host_port(self) -> tuple[str, int]:
        assert self.bind is not None
        return parse_host_port(self.bind)


@dataclass(frozen=True)
class ZenohConfig:
    """The Zenoh transport (``--zenoh*``)."""

    enabled: bool = False
    mode: str = "peer"  # peer | client (of a router) | router
    connect: tuple[str, ...] = ()  # endpoints, e.g. tcp/127.0.0.1:7447
    listen: tuple[str, ...] = ()
    multicast: bool | None = None  # scouting; None: on unless connect / listen name endpoints
    config_file: str | None = None  # a JSON5 file to start from
    prefix: str = DEFAULT_PREFIX  # key-expression prefix

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", _str_tuple(self.connect))
        object.__setattr__(self, "listen", _str_tuple(self.listen))
        problems = []
        if self.mode not in ZENOH_MODES:
            problems.append(f"--zenoh-mode expects peer, client or router, got {self.mode!r}")
        for flag, eps in (("--zenoh-connect", self.connect), ("--zenoh-listen", self.listen)):
            bad = [e for e in eps if "/" not in e.strip("/")]
            problems += [f"{flag} expects PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447), got {e!r}" for e in bad]
        p = self.prefix.strip("/")
        if not p or _KEY_EXPR_SPECIALS & set(p) or "//" in p:
            problems.append(
                f"--zenoh-prefix expects a key expression without wildcards (e.g. rnrdp or lab/rnrdp), got {self.prefix!r}"
            )
        _fail(problems)

    @property
    def multicast_scouting(self) -> bool:
        """Like the client: on with no explicit endpoints, off with them, unless told."""
        if self.multicast is not None:
            return self.multicast
        return not (self.connect or self.listen)


@dataclass(frozen=True)
class OpenpiConfig:
    """openpi's websocket protocol (``--openpi-ws``, :mod:`rnrdp_server.openpi_ws`)."""

    bind: str | None = None  # HOST:PORT (port 0: any free one); None: not served
    model: str | None = None  # a connection that names no model gets this one (--openpi-model)
    obs_map: str | None = None  # JSON file, openpi observation key -> model key (--openpi-obs-map)

    def __post_init__(self) -> None:
        problems = []
        if self.bind is not None:
            try:
                parse_host_port(self.bind)
            except SpecError:
                problems.append(f"--openpi-ws expects HOST:PORT, got {self.bind!r}")
        if self.model is not None and not valid_name(self.model):
            problems.append(f"--openpi-model {self.model!r} must match [A-Za-z0-9_.-]{{1,64}}")
        _fail(problems)

    @property
    def enabled(self) -> bool:
        return self.bind is not None


def _str_tuple(v) -> tuple[str, ...]:
    return (v,) if isinstance(v, str) else tuple(v)


@dataclass(frozen=True)
class ModelsConfig:
    """What to serve.  ``ckpts`` are :class:`CkptSpec` s or ``[NAME=]PATH[:SAMPLER]``
    strings, ``dp_samplers`` :class:`Sampler` s or ``"ddpm,ddim8"``, ``dp_action_horizons``
    ints or ``"1,8"`` (``None``: each checkpoint's own ``T_a``); strings are parsed here."""

    ckpts: tuple[CkptSpec, ...]
    dp_samplers: tuple[Sampler, ...] = (Sampler("ddim", 8),)
    dp_action_horizons: tuple[int, ...] | None = None
    init: str = "ladder"  # RNR-DP buffer initialisation: ladder | ladder-matched | noise
    compile: bool = True  # forwards through frozen TorchScript graphs
    rnrdp_modes: tuple[str, ...] = ("relay",)  # how RNR-DP checkpoints given without a mode are served
    delay_steps: int | None = None  # DP async / rtc, RNR-DP lookahead: d; None = auto (rnrdp_server.execution)
    expected_latency_ms: float = 0.0  # DP async / rtc: the client's own latency, counted into the automatic d
    rtc_overlap: int | None = None  # RTC: guided actions from the current step (None: T_p - T_o + 1 - T_a)
    rtc_beta: float = 5.0  # RTC: guidance-weight clip
    dp_latency_steps: int | None = 0  # DP: each act executes the plan this many steps after its observation's; None: auto
    expected_sessions: int = 1  # DP async / rtc: the batch a chunk is timed at for the automatic d
    delay_slack_steps: int = 1  # DP async / rtc: control periods of slack the automatic d adds

    def __post_init__(self) -> None:
        ckpts = _str_tuple(self.ckpts)
        object.__setattr__(self, "ckpts", tuple(parse_ckpt_spec(c) if isinstance(c, str) else c for c in ckpts))
        if isinstance(self.dp_samplers, str):
            object.__setattr__(self, "dp_samplers", tuple(parse_samplers(self.dp_samplers)))
        else:
            object.__setattr__(self, "dp_samplers", tuple(self.dp_samplers))
        if isinstance(self.dp_action_horizons, str):
            object.__setattr__(self, "dp_action_horizons", tuple(parse_action_horizons(self.dp_action_horizons)))
        elif self.dp_action_horizons is not None:
            object.__setattr__(self, "dp_action_horizons", tuple(self.dp_action_horizons))
        problems = []
        if not self.ckpts:
            problems.append("models.ckpts is empty: give at least one --ckpt")
        problems += [f"--ckpt expects [NAME=]PATH[:SAMPLER], got {c!r}" for c in self.ckpts if not isinstance(c, CkptSpec)]
        if not self.dp_samplers or not all(isinstance(x, Sampler) for x in self.dp_samplers):
            problems.append(f"--dp-samplers expects samplers such as ddim8 or ddpm,ddim8, got {self.dp_samplers!r}")
        elif len({x.suffix for x in self.dp_samplers}) != len(self.dp_samplers):
            problems.append(f"--dp-samplers {','.join(x.suffix for x in self.dp_samplers)!r} lists a sampler twice")
        ta = self.dp_action_horizons
        if ta is not None and (not ta or not all(isinstance(x, int) and x >= 1 for x in ta) or len(set(ta)) != len(ta)):
            problems.append(f"--dp-action-horizon expects distinct ints >= 1, got {ta!r}")
        if self.init not in INITS:
            problems.append(f"--init expects one of {', '.join(INITS)}, got {self.init!r}")
        if isinstance(self.rnrdp_modes, str):
            object.__setattr__(self, "rnrdp_modes", tuple(parse_rnrdp_modes(self.rnrdp_modes)))
        if not self.rnrdp_modes or any(m not in RNRDP_EXECUTIONS for m in self.rnrdp_modes):
            problems.append(f"--rnrdp-modes expects {RNRDP_MODES_TEXT}, got {self.rnrdp_modes!r}")
        if self.delay_steps is not None and (not isinstance(self.delay_steps, int) or self.delay_steps < 1):
            problems.append(f"--delay-steps expects an int >= 1 or auto, got {self.delay_steps!r}")
        if not (self.expected_latency_ms >= 0 and self.expected_latency_ms < 1e6):
            problems.append(f"--expected-latency-ms expects a number of ms >= 0, got {self.expected_latency_ms!r}")
        if self.rtc_overlap is not None and (not isinstance(self.rtc_overlap, int) or self.rtc_overlap < 1):
            problems.append(f"--rtc-overlap expects an int >= 1, got {self.rtc_overlap!r}")
        if not (self.rtc_beta > 0 and self.rtc_beta < 1e6):
            problems.append(f"--rtc-beta expects a number > 0, got {self.rtc_beta!r}")
        if self.dp_latency_steps is not None and not (type(self.dp_latency_steps) is int and self.dp_latency_steps >= 0):
            problems.append(f"--dp-latency-steps expects an int >= 0 or auto, got {self.dp_latency_steps!r}")
        if not (type(self.delay_slack_steps) is int and 0 <= self.delay_slack_steps <= 64):
            problems.append(f"--delay-slack-steps expects an int in [0, 64], got {self.delay_slack_steps!r}")
        if not (type(self.expected_sessions) is int and 1 <= self.expected_sessions <= 4096):
            problems.append(f"--expected-sessions expects an int in [1, 4096], got {self.expected_sessions!r}")
        _fail(problems)


@dataclass(frozen=True)
class ServerConfig:
    """Everything ``rnrdp-serve`` runs with (see the module docstring)."""

    models: ModelsConfig
    engine: ServeConfig = field(default_factory=ServeConfig)
    http: HttpConfig = field(default_factory=HttpConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    openpi: OpenpiConfig = field(default_factory=OpenpiConfig)
    device: str = "auto"  # auto (CUDA when available) | cpu | cuda | cuda:N
    precision: str = "auto"  # forward precision: auto | fp32 | bf16 (rnrdp.precision)
    runtime: str = "torch"  # what runs the fp32 forward: torch | openvino | onnxruntime (rnrdp.runtime)
    api_keys: str | None = None  # NAME:KEY file (rnrdp_server.auth); None: an open server
    torch_threads: int | None = None  # intra-op threads per forward (None: 1)
    switch_interval_ms: float = 1.0  # Python thread switch interval

    def __post_init__(self) -> None:
        problems = []
        for name, kind in (("models", ModelsConfig), ("engine", ServeConfig), ("http", HttpConfig), ("zenoh", ZenohConfig),
                           ("openpi", OpenpiConfig)):
            if not isinstance(getattr(self, name), kind):
                problems.append(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        if not problems and not (self.http.enabled or self.zenoh.enabled or self.openpi.enabled):
            problems.append("nothing to serve on: --no-http without --zenoh or --openpi-ws")
        if not isinstance(self.device, str) or not _DEVICE_RE.match(self.device.strip().lower()):
            problems.append(f"--device expects auto, cpu, cuda or cuda:N, got {self.device!r}")
        if self.precision not in PRECISIONS:
            problems.append(f"--precision expects auto, fp32 or bf16, got {self.precision!r}")
        if self.runtime not in RUNTIMES:
            problems.append(f"--runtime expects {', '.join(RUNTIMES)}, got {self.runtime!r}")
        if self.torch_threads is not None and not (isinstance(self.torch_threads, int) and self.torch_threads >= 1):
            problems.append(f"--torch-threads expects an int >= 1, got {self.torch_threads!r}")
        if not self.switch_interval_ms >= 0:
            problems.append(f"--switch-interval-ms expects a time >= 0, got {self.switch_interval_ms!r}")
        if self.api_keys is not None and not (isinstance(self.api_keys, str) and self.api_keys.strip()):
            problems.append(f"--api-keys expects a file, got {self.api_keys!r}")
        _fail(problems)
