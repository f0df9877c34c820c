"""The network's forward on another CPU runtime: OpenVINO or ONNX Runtime, checked against torch.

``--runtime`` on the server (and :func:`apply_runtime`) picks one of :data:`RUNTIMES`:

* ``torch``: the frozen TorchScript graph (:meth:`rnrdp.policy.Policy.compile_for_inference`).
* ``openvino``: the same network exported to ONNX and compiled by OpenVINO for this CPU, in
  float32 (``INFERENCE_PRECISION_HINT f32``: OpenVINO would otherwise pick bf16 on an AMX CPU).
* ``onnxruntime``: the same ONNX file run by ONNX Runtime's CPU execution provider.

Why: at B = 1 a forward is a few hundred small ops, bound by per-op overhead rather than
FLOPs (0.21 GFLOP for the paper-size Relocate UNet).  Both runtimes fuse the convolutions,
GroupNorm and Mish and plan memory ahead; measured on this 2-core VM, one thread, the
paper-size forward at B = 1: torch graph 4.6 ms, ONNX Runtime 2.9 ms, OpenVINO 2.0 ms, and
OpenVINO with the relay's fixed slot labels folded in 1.4 ms (``bench/bench_relay_step.py``).

Two exports per RNR-DP network: one with the levels ``(1|B, L)`` as an input (DP chunks,
``ladder-matched`` warm-up rows), and one with the relay's labels ``[0..f-1]`` baked in,
so the level embedding and every block's per-slot FiLM term fold into constants.  The
exports are cached next to the checkpoint (``X/runtime/`` for a folder, ``X.pt.runtime/``
for a file, else ``~/.cache/rnrdp/runtime``), named by the digest of the weights, so a
restart compiles but does not export again; an unreadable cached file is exported afresh.

Before it is served, the runtime is checked like bf16 (:func:`rnrdp.precision.check_actions`):
a few acts of fixed sessions on fixed observations, whose executed actions must agree with
torch's within :data:`TOLERANCE` of each action dimension's range; a network that does
not keeps torch, and :class:`RuntimeInfo` says why.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn

RUNTIMES = ("torch", "openvino", "onnxruntime")
# Executed actions may differ from torch's by at most this fraction of each action
# dimension's range.  Both runtimes compute in float32 with other kernels; on the shipped
# checkpoints the gap is about 1e-6 of the range, so anything near this bound is a fault.
TOLERANCE = 1e-3
EXPORT_VERSION = 1  # bump when the export changes, so cached files of the old one are not used
OPSET = 17

log = logging.getLogger("rnrdp.runtime")


class RuntimeUnavailable(RuntimeError):
    """The requested runtime cannot be used here at all (its package is missing, or not a CPU)."""


@dataclass
class RuntimeInfo:
    """What ``/models`` reports of ``--runtime``."""

    requested: str = "torch"
    runtime: str = "torch"  # what is served
    check: dict[str, Any] = field(default_factory=dict)
    exports: list[str] = field(default_factory=list)  # the cached ONNX files in use
    exported: bool = False  # whether this load wrote them (False: read from the cache)
    note: str = ""

    def as_dict(self) -> dict:
        return {"requested": self.requested, "runtime": self.runtime, "check": self.check or None,
                "exports": self.exports or None, "exported": self.exported, "note": self.note or None}


# -- export ---------------------------------------------------------------------------------


class _FixedLevels(nn.Module):
    """``net`` with its levels fixed to ``levels (1, L)``: the export's constant-folding
    pass turns the level embedding and each block's per-slot FiLM term into constants."""

    def __init__(self, net: nn.Module, levels: Tensor):
        super().__init__()
        self.net = net
        self.register_buffer("levels", levels.clone())

    def forward(self, sample: Tensor, obs_cond: Tensor) -> Tensor:
        return self.net(sample, self.levels, obs_cond)


def weights_digest(model: nn.Module) -> str:
    """sha256 of the network's tensors, by name, dtype, shape and bytes."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.view(torch.int16).numpy().tobytes())
    return h.hexdigest()


def cache_dir_for(checkpoint: str | os.PathLike | None) -> Path:
    """Where a checkpoint's exports go: next to it when that is writable, else the user cache."""
    fallback = Path(os.environ.get("RNRDP_RUNTIME_CACHE") or Path.home() / ".cache" / "rnrdp" / "runtime")
    if checkpoint is None:
        return fallback
    p = Path(checkpoint)
    if not p.exists() and p.suffix == ".pt" and p.with_suffix("").is_dir():
        p = p.with_suffix("")  # X.pt that moved to the folder X/ (rnrdp.checkpoint's fallback)
    d = p / "runtime" if p.is_dir() else p.with_name(p.name + ".runtime")
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".probe-{os.getpid()}"
        probe.touch()
        probe.unlink()
        return d
    except OSError:
        return fallback


def _example(policy, batch: int) -> tuple[Tensor, Tensor, Tensor]:
    c, L = policy.cfg, policy.net_length
    g = torch.Generator().manual_seed(0)
    return (torch.randn(batch, L, c.action_dim, generator=g), torch.arange(L)[None].expand(batch, L).contiguous(),
            torch.randn(batch, c.obs_horizon * c.frame_dim, generator=g))


def export_onnx(policy, path: Path, fixed_levels: Tensor | None = None) -> None:
    """The policy's network as ONNX at ``path`` (written to a temporary name, then renamed):
    inputs ``sample (B, L, C_a)``, ``levels (B|1, L)`` int64 unless ``fixed_levels``, and
    ``obs_cond (B, T_o*C_o)``; output ``(B, L, C_a)``.  ``B`` is dynamic; ``L`` is the policy's."""
    model = policy.model.cpu().eval() if policy.device.type != "cpu" else policy.model
    x, lv, o = _example(policy, 2)
    if fixed_levels is None:
        module, args = model, (x, lv, o)
        names = ["sample", "levels", "obs_cond"]
        axes = {"sample": {0: "B"}, "levels": {0: "B_levels"}, "obs_cond": {0: "B"}, "eps": {0: "B"}}
    else:
        module, args = _FixedLevels(model, fixed_levels.cpu()), (x, o)
        names = ["sample", "obs_cond"]
        axes = {"sample": {0: "B"}, "obs_cond": {0: "B"}, "eps": {0: "B"}}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RuntimeUnavailable(f"cannot write the runtime cache {path.parent} ({e.strerror or e}); "
                                 "set RNRDP_RUNTIME_CACHE to a writable folder") from None
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer notes about shape-dependent Python ints (L is fixed)
            torch.onnx.export(module, args, str(tmp), input_names=names, output_names=["eps"], dynamic_axes=axes,
                              opset_version=OPSET, dynamo=False)
        os.replace(tmp, path)
    except OSError as e:
        raise RuntimeUnavailable(f"cannot write the runtime cache {path.parent} ({e.strerror or e}); "
                                 "set RNRDP_RUNTIME_CACHE to a writable folder") from None
    finally:
        tmp.unlink(missing_ok=True)
        if policy.device.type != "cpu":
            policy.model.to(policy.device)


# -- runtimes -------------------------------------------------------------------------------


class _OpenvinoModel:
    """One ONNX file, compiled once per forward running at the same time: a pool of
    infer requests, each of its own compiled model, one taken per call (the engine's CPU
    shards forward in parallel, and a request is not thread-safe).  Another model is
    compiled only when every one is busy, so there are as many as forwards ever ran at
    once (not one per thread: transports may start and retire threads).

    Each model has one stream and the same settings, so every one computes exactly what
    the first, which the load-time check saw, computes.  Why not one model with a stream
    per shard: two streams ran the shards at once too, but made RNR-DP's executed actions
    differ from torch's by up to 0.7% of the range in some starts and 1e-7 in others, the
    same weights and inputs: not deterministic."""

    def __init__(self, path: Path, threads: int):
        import openvino as ov

        self._core = ov.Core()
        self._model = self._core.read_model(str(path))
        # pinning off: pinned, every model's thread went to the same core, and two shards
        # took as long in two threads as one after another (39.8 vs 38.9 ms)
        self._cfg = {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32",
                     "ENABLE_CPU_PINNING": False}
        self._lock = threading.Lock()
        self._free = [self._new_request()]  # compiled here, so a broken file fails at load
        self.compiled_models = 1

    def _new_request(self) -> tuple:
        compiled = self._core.compile_model(self._model, "CPU", self._cfg)
        return compiled.create_infer_request(), compiled.output(0)

    def __call__(self, feed: dict[str, np.ndarray]) -> np.ndarray:
        with self._lock:
            got = self._free.pop() if self._free else None
            if got is None:
                self.compiled_models += 1
        if got is None:
            got = self._new_request()
        try:
            req, out = got
            return req.infer(feed, share_inputs=True, share_outputs=False)[out]  # a copy: the request reuses its buffers
        finally:
            with self._lock:
                self._free.append(got)


class _OrtModel:
    def __init__(self, path: Path, threads: int):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    def __call__(self, feed: dict[str, np.ndarray]) -> np.ndarray:
        return self.session.run(None, feed)[0]  # run is thread-safe


_BACKENDS = {"openvino": ("openvino", _OpenvinoModel), "onnxruntime": ("onnxruntime", _OrtModel)}


class RuntimeNet:
    """What a policy's forwards call instead of its torch network: ``(sample, levels,
    obs_cond) -> (B, L, C_a)`` float32, through ``fixed`` when ``levels`` is the one fixed
    row it was exported with, else through ``general``."""

    def __init__(self, general: Callable, fixed: Callable | None = None, fixed_levels: Tensor | None = None):
        self.general, self.fixed = general, fixed
        self.fixed_levels = None if fixed_levels is None else fixed_levels.cpu()

    @staticmethod
    def _np(t: Tensor) -> np.ndarray:
        return t.detach().contiguous().numpy()

    def __call__(self, sample: Tensor, levels: Tensor, obs_cond: Tensor) -> Tensor:
        s, o = self._np(sample.float()), self._np(obs_cond.float())
        if self.fixed is not None and levels.shape[0] == 1 and torch.equal(levels, self.fixed_levels):
            out = self.fixed({"sample": s, "obs_cond": o})
        else:
            out = self.general({"sample": s, "levels": self._np(levels.long()), "obs_cond": o})
        return torch.from_numpy(out)


def _load_or_export(policy, backend: type, path: Path, fixed_levels: Tensor | None, threads: int) -> tuple[Callable, bool]:
    """The backend on ``path``, exporting first when it is missing or unreadable; whether it exported."""
    if path.exists():
        try:
            return backend(path, threads), False
        except Exception as e:  # noqa: BLE001 - any parse or compile failure of a cached file: export it again
            log.warning("runtime cache %s is unreadable (%s: %s); exporting it again", path, type(e).__name__,
                        str(e).splitlines()[0] if str(e) else "")
    export_onnx(policy, path, fixed_levels)
    return backend(path, threads), True


def runtime_net(policy, runtime: str, cache_dir: Path, threads: int | None = None) -> tuple[RuntimeNet, list[str], bool]:
    """The policy's network on ``runtime`` (exported or read from ``cache_dir``), the files it
    uses and whether any was exported now; RuntimeUnavailable where it cannot run here."""
    if runtime not in _BACKENDS:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if policy.device.type != "cpu":
        raise RuntimeUnavailable(f"--runtime {runtime} runs on the CPU; this policy is on {policy.device}")
    module, backend = _BACKENDS[runtime]
    try:
        __import__(module)
        import onnx  # noqa: F401 - torch.onnx.export writes through it
    except ImportError as e:
        raise RuntimeUnavailable(f"--runtime {runtime} needs the {e.name} package: pip install 'rnrdp[runtime]'") from None
    threads = threads or torch.get_num_threads()
    stem = f"{weights_digest(policy.model)[:20]}-L{policy.net_length}-v{EXPORT_VERSION}"
    general_path = cache_dir / f"{stem}.onnx"
    general, wrote = _load_or_export(policy, backend, general_path, None, threads)
    files = [str(general_path)]
    fixed = fixed_levels = None
    if policy.kind == "rnrdp":
        fixed_levels = torch.arange(policy.net_length)[None]
        fixed_path = cache_dir / f"{stem}-relay-labels.onnx"
        fixed, wrote_fixed = _load_or_export(policy, backend, fixed_path, fixed_levels, threads)
        files.append(str(fixed_path))
        wrote = wrote or wrote_fixed
    return RuntimeNet(general, fixed, fixed_levels), files, wrote


def apply_runtime(policy, requested: str, checkpoint: str | None = None, check: bool = True,
                  tolerance: float = TOLERANCE, cache_dir: Path | None = None) -> RuntimeInfo:
    """Set ``policy.net`` for ``requested`` (one of :data:`RUNTIMES`) when it passes the check,
    and return what was chosen.  ``torch`` leaves the policy as it is.  RuntimeUnavailable
    where the runtime cannot run here at all."""
    from rnrdp.precision import check_actions

    if requested not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got {requested!r}")
    info = RuntimeInfo(requested=requested)
    if requested == "torch":
        return info
    if policy.kind == "edm" or policy.cfg.cp_teacher == "edm":
        # the exports take int64 levels; EDM's (DP-EDM's and its students') are 25 ln(sigma), continuous
        who = "DP-EDM's" if policy.kind == "edm" else "an EDM-distilled Consistency Policy's"
        info.note = f"--runtime {requested}: {who} noise levels are continuous, the export's are integers; serving torch"
        return info
    net, info.exports, info.exported = runtime_net(policy, requested, cache_dir or cache_dir_for(checkpoint))
    if check:
        info.check = check_actions(policy, policy.net, net)
        info.check["tolerance_rel"] = tolerance
        if not info.check["max_rel"] <= tolerance:
            info.note = (f"{requested} check failed: executed actions differ from torch by {info.check['max_rel']:.3%} "
                         f"of the action range (tolerance {tolerance:.3%}); serving torch")
            return info
    policy.net, info.runtime = net, requested
    return info
