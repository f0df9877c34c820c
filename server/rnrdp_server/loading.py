"""Model loading: ``--ckpt`` specs -> :class:`~rnrdp_server.engine.ServedModel` s.

One pass per server start:

1. each checkpoint file is read once (:class:`_Checkpoints`), however many models it serves;
2. an RNR-DP checkpoint becomes one relay policy per mode (``relay``, ``pipelined``, ``lookahead``); a
   Diffusion Policy checkpoint becomes one policy per (sampler and execution, ``T_a``), and a
   Streaming Diffusion Policy, Consistency Policy or DP-EDM one per sampler (and, CP and
   DP-EDM, ``T_a``), all sharing the first one's network and compiled graph
   (:meth:`rnrdp.policy.Policy.share_weights`);
3. ``--runtime`` and then ``--precision`` are applied once per distinct network
   (:func:`apply_runtimes`, :func:`apply_precisions`);
4. on CUDA, relay steps get CUDA graphs per batch bucket (:func:`attach_cuda_graphs`);
5. DP ``async`` / ``rtc`` models get their delay ``d`` (:mod:`rnrdp_server.execution`).

:func:`load_served` does all of it from a :class:`~rnrdp_server.config.ServerConfig`;
:func:`load_models` is the same with loose arguments (tests, benchmarks).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING

from rnrdp_server.config import (
    CP_SAMPLERS,
    EDM_SAMPLERS,
    RNRDP_MODES_TEXT,
    CkptSpec,
    Sampler,
    SpecError,
    default_name,
    parse_samplers,
    sampler_misfit,
)
from rnrdp_server.execution import ExecutionSettings, resolve_delays

if TYPE_CHECKING:
    from rnrdp_server.config import ServerConfig
    from rnrdp_server.engine import ServedModel

log = logging.getLogger("rnrdp_server")


def resolve_device(value: str) -> str:
    """``--device`` -> a torch device string (``auto``: ``cuda`` when available, else ``cpu``);
    SpecError for anything else, or for CUDA where this torch has none."""
    import torch

    v = value.strip().lower()
    if v == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(v)
    except (RuntimeError, ValueError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise SpecError(f"--device expects auto, cpu, cuda or cuda:N, got {value!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is a CPU-only build" if torch.version.cuda is None else "no CUDA device is visible"
            raise SpecError(f"--device {value}: CUDA is not available ({why}); use --device cpu")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise SpecError(f"--device {value}: this machine has {n} CUDA device{'s' if n != 1 else ''} (cuda:0..cuda:{n - 1})")
    return v


def torch_device_type(device: str) -> str:
    return device.split(":", 1)[0]


class _Checkpoints:
    """Each file read once; the first DP policy built from a file is the one its twins
    (other samplers, other ``T_a``) share the network with."""

    def __init__(self, device: str, compile: bool):
        self.device = device
        self.compile = compile
        self._files: dict[str, object] = {}
        self._first_dp: dict[str, object] = {}
        self._first_relay: dict[tuple, object] = {}
        self.rtc_beta = 5.0

    def get(self, path: str):
        from rnrdp.checkpoint import load_checkpoint

        ckpt = self._files.get(path)
        if ckpt is None:
            ckpt = self._files[path] = load_checkpoint(path)
        return ckpt

    def relay_policy(self, path: str, init: str, mode: str = "relay"):
        """A ``mode`` other than ``relay`` shares the ``relay`` policy's network (built first);
        a look-ahead's ``d`` is provisional until :func:`resolve_delays`."""
        from rnrdp.checkpoint import build_policy, policy_class

        key = (path, init)
        first = self._first_relay.get(key)
        if first is None:
            first = self._first_relay[key] = build_policy(self.get(path), device=self.device, compile=self.compile, init=init)
        if mode == "relay":
            return first
        ckpt = self.get(path)
        cls, kw = policy_class("rnrdp", mode), {"lookahead": 0} if mode == "lookahead" else {}
        pol = cls(ckpt.config, first.model, ckpt.obs_normalizer, ckpt.action_normalizer, device=self.device, init=init,
                  **kw)
        pol.share_weights(first)
        return pol

    def dp_policy(self, path: str, action_horizon: int, sampler: Sampler):
        """A DP policy executing ``action_horizon`` actions per plan; the file's first one
        builds (and compiles) the network, later ones share it."""
        from rnrdp.checkpoint import build_policy, policy_class

        ckpt = self.get(path)
        cfg = ckpt.config
        try:  # the network does not depend on T_a: only how much of each plan is executed
            cfg_ta = dataclasses.replace(cfg, action_horizon=action_horizon)
        except ValueError as e:
            raise SpecError(f"{path}: --dp-action-horizon {action_horizon}: {e}") from None
        kw = sampler.policy_kwargs()
        execution = kw.pop("execution", "sync")
        if execution != "sync":  # a provisional d: resolve_delays sets the real one
            kw.update(mode=execution, delay_steps=1, beta=self.rtc_beta)
        first = self._first_dp.get(path)
        if first is None:
            ck = ckpt if action_horizon == cfg.action_horizon else dataclasses.replace(ckpt, config=cfg_ta)
            sync_kw = {k: v for k, v in sampler.policy_kwargs().items() if k != "execution"}
            first = self._first_dp[path] = build_policy(ck, device=self.device, compile=self.compile, **sync_kw)
            if execution == "sync":
                return first
        cls = policy_class("dp", execution)
        try:
            pol = cls(cfg_ta, first.model, ckpt.obs_normalizer, ckpt.action_normalizer, device=self.device, **kw)
        except ValueError as e:
            raise SpecError(f"{path}: {sampler.suffix}: {e}") from None
        pol.share_weights(first)
        return pol


    def twin_policy(self, path: str, sampler: Sampler, action_horizon: int | None = None):
        """An SDP, CP or DP-EDM policy with ``sampler`` (SDP: its steps per plan; CP: its chain;
        DP-EDM: its Heun steps) and, for CP and DP-EDM, ``action_horizon`` actions executed per
        plan (None: its own); the file's first one builds (and compiles) the network, later
        ones share it."""
        from rnrdp.checkpoint import build_policy, policy_class

        ckpt = self.get(path)
        kind = ckpt.config.kind
        if sampler.execution != "sync":
            raise SpecError(f"{path}: :{sampler.suffix}: async and rtc are Diffusion Policy executions; "
                            + {"sdp": "Streaming Diffusion Policy is served as it plans (ddpm or ddimN)",
                               "edm": "DP-EDM is served as it plans (heunN)"}.get(
                                   kind, "a Consistency Policy is served as it plans (cmN)"))
        want = sampler_misfit(kind, sampler)
        if want is not None:
            article = "an" if kind == "edm" else "a"
            raise SpecError(f"{path}: :{sampler.suffix} does not apply to {article} {kind} checkpoint; it takes {want}")
        kw = sampler.policy_kwargs()
        first = self._first_dp.get(path)
        try:
            cfg = ckpt.config if action_horizon is None else dataclasses.replace(ckpt.config, action_horizon=action_horizon)
            if first is None and cfg == ckpt.config:
                first = self._first_dp[path] = build_policy(ckpt, device=self.device, compile=self.compile, **kw)
                return first
            if first is None:
                first = self._first_dp[path] = build_policy(dataclasses.replace(ckpt, config=cfg), device=self.device,
                                                            compile=self.compile, **kw)
                return first
            pol = policy_class(kind)(cfg, first.model, ckpt.obs_normalizer, ckpt.action_normalizer,
                                     device=self.device, **kw)
        except ValueError as e:
            what = sampler.suffix if action_horizon is None else f"{sampler.suffix} at T_a = {action_horizon}"
            raise SpecError(f"{path}: :{what}: {e}") from None
        pol.share_weights(first)
        return pol


def build_served(
    specs: Sequence[CkptSpec], samplers: Sequence[Sampler], device: str, init: str, compile: bool = True,
    action_horizons: Sequence[int] | None = None, execution: ExecutionSettings | None = None,
) -> list[ServedModel]:
    """The served models of ``specs``, in order, at fp32 and without CUDA graphs; SpecError
    for a spec that cannot be served as written, or for two models of one name."""
    from rnrdp_server.engine import ServedModel

    ex = execution or ExecutionSettings()
    files = _Checkpoints(device, compile)
    files.rtc_beta = ex.rtc_beta
    out: list[ServedModel] = []
    for spec in specs:
        cfg = files.get(spec.path).config
        if cfg.kind == "rnrdp":
            if spec.sampler is not None:
                why = ("async and rtc are Diffusion Policy executions; RNR-DP is served " + RNRDP_MODES_TEXT.replace(" and/or", " or")
                       if spec.sampler.execution != "sync" else "an RNR-DP checkpoint takes no sampler")
                raise SpecError(f"{spec.path}: {why} (got :{spec.sampler.suffix})")
            modes = [spec.rnrdp_mode] if spec.rnrdp_mode is not None else list(ex.rnrdp_modes)
            one = len(modes) == 1  # NAME= names the one model, else it is the stem of each
            for mode in modes:
                name = spec.name if one and spec.name else default_name(cfg.task, "rnrdp", None, obs_mode=cfg.obs_mode,
                                                                        stem=spec.name)
                if mode != "relay" and not (one and spec.name):
                    name = f"{name}-{mode}"
                out.append(ServedModel(name, files.relay_policy(spec.path, init, mode), checkpoint=spec.path, init=init))
            continue
        if spec.rnrdp_mode is not None:
            raise SpecError(f"{spec.path}: :{spec.rnrdp_mode} is an RNR-DP execution; a DP checkpoint takes a sampler "
                            "such as ddim8, ddim8-async or ddim8-rtc")
        chosen = [spec.sampler] if spec.sampler is not None else list(samplers)
        if cfg.kind in ("sdp", "cp", "edm"):
            if cfg.kind in ("cp", "edm") and spec.sampler is None:  # --dp-samplers are DP's and SDP's
                chosen = parse_samplers(CP_SAMPLERS if cfg.kind == "cp" else EDM_SAMPLERS)
            # SDP's chunk is its T_a; CP and DP-EDM execute any T_a of their plan, as DP (--dp-action-horizon)
            horizons = [None] if cfg.kind == "sdp" else [None if ta == cfg.action_horizon else ta
                                                        for ta in (action_horizons or [cfg.action_horizon])]
            one = len(chosen) * len(horizons) == 1
            for ta in horizons:
                for smp in chosen:
                    name = spec.name if one and spec.name else default_name(cfg.task, cfg.kind, smp, ta,
                                                                            obs_mode=cfg.obs_mode, stem=spec.name)
                    out.append(ServedModel(name, files.twin_policy(spec.path, smp, ta), checkpoint=spec.path))
            continue
        if any(smp.kind == "cm" for smp in chosen):
            raise SpecError(f"{spec.path}: cmN is a Consistency Policy's chain; a DP checkpoint takes ddpm or ddimN "
                            "(distil one with rnrdp-train --policy cp --teacher DP)")
        heun = next((smp for smp in chosen if smp.kind == "heun"), None)
        if heun is not None:
            raise SpecError(f"{spec.path}: :{heun.suffix} is DP-EDM's Heun sampler; a DP checkpoint takes ddpm or ddimN "
                            "(train one with rnrdp-train --policy edm)")
        horizons = list(action_horizons or [cfg.action_horizon])
        one = len(chosen) * len(horizons) == 1
        for ta in horizons:
            for smp in chosen:
                pol = files.dp_policy(spec.path, ta, smp)
                name = spec.name if one and spec.name else default_name(
                    cfg.task, "dp", smp, None if ta == cfg.action_horizon else ta, obs_mode=cfg.obs_mode, stem=spec.name
                )
                out.append(ServedModel(name, pol, checkpoint=spec.path))
    names = [m.name for m in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SpecError(f"several models would be named {dup}; give them names with --ckpt NAME=PATH")
    return out


def _each_network(models, attr: str):
    """The models whose network no earlier model has, in order; each later model of the same
    network (another sampler or ``T_a``) shares the first's forward and its ``attr``, set
    by the caller on the first before the generator moves on."""
    done: dict[int, object] = {}
    for m in models:
        first = done.get(id(m.policy.model))
        if first is not None:
            m.policy.share_weights(first.policy)
            setattr(m, attr, getattr(first, attr))
            continue
        done[id(m.policy.model)] = m
        yield m


def apply_runtimes(models, runtime: str) -> None:
    """``--runtime`` on every distinct network once, with a log line per network saying what
    runs its fp32 forward and why; SpecError where the runtime cannot run here at all."""
    if runtime == "torch":
        return
    from rnrdp.runtime import RuntimeUnavailable, apply_runtime

    for m in _each_network(models, "runtime"):
        try:
            m.runtime = info = apply_runtime(m.policy, runtime, checkpoint=m.checkpoint)
        except RuntimeUnavailable as e:
            raise SpecError(str(e)) from None
        gap = f"; actions vs torch: {info.check['max_rel']:.2e} of the range at most" if info.check else ""
        how = "exported to" if info.exported else "read from the cache"
        if info.runtime != runtime:
            log.warning("model %s: --runtime %s: %s%s", m.name, runtime, info.note, gap)
        else:
            log.info("model %s: --runtime %s (%s %s)%s", m.name, runtime, how, ", ".join(info.exports), gap)


def apply_precisions(models, precision: str, max_batch: int) -> None:
    """``--precision`` on every distinct network once (models sharing a network share its
    choice), with a log line per network saying what it serves in and why."""
    from rnrdp.precision import apply_precision

    for m in _each_network(models, "precision"):
        m.precision = info = apply_precision(m.policy, precision, max_batch)
        if precision == "fp32":
            continue
        chk = info.check
        gap = f"; bf16 vs fp32 actions: {chk['max_rel']:.2%} of the range at most ({chk['max_abs']:.4g} raw)" if chk else ""
        if info.precision == "fp32":
            log.warning("model %s: --precision %s: %s%s", m.name, precision, info.note, gap)
        else:
            log.info("model %s: --precision %s: %s, bf16 from batch %d%s", m.name, precision, info.precision, info.bf16_from_batch, gap)


def attach_cuda_graphs(models, device: str, max_batch: int) -> None:
    """On CUDA: RNR-DP relay steps replayed as CUDA graphs per batch bucket
    (:func:`rnrdp.cuda_graphs.attach`); nothing elsewhere."""
    if torch_device_type(device) != "cuda":
        return
    from rnrdp.cuda_graphs import attach

    for m in models:
        attach(m.policy, max_batch)


def load_models(
    specs: Sequence[CkptSpec], samplers_arg: str | Sequence[Sampler], device: str, init: str, compile: bool = True,
    action_horizons: Sequence[int] | None = None, precision: str = "fp32", max_batch: int = 32,
    execution: ExecutionSettings | None = None, runtime: str = "torch",
) -> list[ServedModel]:
    """Load every checkpoint once and build the served models.  ``samplers_arg``: the DP
    samplers for specs without one (``"ddpm,ddim8"`` or :class:`Sampler` s);
    ``action_horizons``: the DP ``T_a`` values to serve each DP (checkpoint, sampler) at
    (``None``: its own); ``precision``: ``--precision`` (:func:`apply_precisions`);
    ``runtime``: ``--runtime`` (:func:`apply_runtimes`), applied first, so a bf16 check and
    sweep compare against the runtime's fp32 forward."""
    samplers = parse_samplers(samplers_arg) if isinstance(samplers_arg, str) else list(samplers_arg)
    out = build_served(specs, samplers, device, init, compile=compile, action_horizons=action_horizons,
                       execution=execution)
    apply_runtimes(out, runtime)
    apply_precisions(out, precision, max_batch)
    attach_cuda_graphs(out, device, max_batch)
    try:
        resolve_delays(out, execution or ExecutionSettings())
    except ValueError as e:
        raise SpecError(str(e)) from None
    return out


def load_served(cfg: ServerConfig, device: str | None = None) -> list[ServedModel]:
    """The models of ``cfg.models`` on ``device`` (default: ``cfg.device`` resolved), at
    ``cfg.precision``; a checkpoint that cannot be read is a SpecError (one CLI line)."""
    from rnrdp.checkpoint import CheckpointError

    m = cfg.models
    try:
        return load_models(
            m.ckpts, m.dp_samplers, device or resolve_device(cfg.device), m.init, compile=m.compile,
            action_horizons=m.dp_action_horizons, precision=cfg.precision, max_batch=cfg.engine.max_batch,
            runtime=cfg.runtime, execution=ExecutionSettings(m.rnrdp_modes, m.delay_steps, m.expected_latency_ms, m.rtc_overlap, m.rtc_beta,
                                        cfg.engine.forward_delay_ms, m.dp_latency_steps,
                                        min(m.expected_sessions, cfg.engine.max_batch), m.delay_slack_steps),
        )
    except CheckpointError as e:
        raise SpecError(str(e)) from None
