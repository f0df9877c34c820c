"""bf16 forwards: the network in bfloat16 from some batch size on, checked against fp32.

``--precision`` on the server picks one of :data:`PRECISIONS`:

* ``fp32``: every forward in float32 (what every pinned action stream was made with).
* ``bf16``: every forward under bf16 autocast (matmuls and convolutions in bfloat16, norms
  and the DDPM step in float32); on this CPU that pays only for big batches.
* ``auto``: measured at load: forwards at batch sizes 1, 2, 4, ... ``max_batch`` in both
  precisions, and bf16 from the smallest batch size at which it is faster by
  :data:`MIN_GAIN` there and at every larger size measured (fp32 below).

Either bf16 mode first checks the network: a few acts of a fixed set of sessions on fixed
observations in both precisions, whose executed actions (DP: the executed part of each
chunk) must agree within :data:`TOLERANCE` of each action dimension's range; a network
that does not stays fp32 (:func:`apply_precision` says so in its result and the server logs
it).

How bf16 meets the TorchScript graph (:meth:`rnrdp.policy.Policy.compile_for_inference`): a
second graph traced *under* autocast, which bakes the casts into the graph.  Measured on
this CPU (Relocate-sized UNet, one thread): it ran B = 128 in 218-282 ms against 335 ms for
autocast around the eager module and 515 ms for the fp32 graph, and B = 8 in 19-23 ms
against 35 ms eager autocast.  Without a compiled graph the bf16 side is autocast around the
module.  The engine's CPU shards each run their own forward, so the batch size compared with
the threshold is the shard's.

A session's actions are a pure function of its seed and observations *at a given
precision*: with ``auto`` a session may run in fp32 in a small batch and in bf16 in a big
one, and then its actions move by at most about the checked tolerance.
"""

from __future__ import annotations

import statistics
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import Tensor

PRECISIONS = ("auto", "fp32", "bf16")
# Executed actions of bf16 vs fp32 on the check's fixed inputs may differ by at most this
# fraction of each action dimension's range.  Measured on the shipped checkpoints
# (bench/bf16_check.py): 0.2-0.6% for 11 of the 12, 2.4% for door-dp; stackcube-v0-rnrdp
# 7.3% (mean 0.3%): one element of one act diverges, so that network stays fp32.
TOLERANCE = 0.03
MIN_GAIN = 0.10  # auto: bf16 must be this much faster to be used (timing noise is not a gain)


class MixedNet:
    """What a policy's forwards call instead of its fp32 network: batches of at least
    ``threshold`` rows go through ``bf16`` (its outputs cast back to float32), smaller ones
    through ``fp32``."""

    def __init__(self, fp32: Callable, bf16: Callable, threshold: int):
        self.fp32, self.bf16, self.threshold = fp32, bf16, int(threshold)

    def __call__(self, sample: Tensor, levels: Tensor, obs_cond: Tensor) -> Tensor:
        if sample.shape[0] >= self.threshold:
            return self.bf16(sample, levels, obs_cond).float()
        return self.fp32(sample, levels, obs_cond)


@dataclass
class PrecisionInfo:
    """What ``/models`` reports."""

    requested: str = "fp32"
    precision: str = "fp32"  # what is served: fp32, bf16 or mixed (bf16 from bf16_from_batch on)
    bf16_from_batch: int | None = None
    check: dict[str, Any] = field(default_factory=dict)  # the bf16 check's figures
    note: str = ""

    def as_dict(self) -> dict:
        return {"requested": self.requested, "precision": self.precision, "bf16_from_batch": self.bf16_from_batch,
                "bf16_check": self.check or None, "note": self.note or None}


def _autocast(device: torch.device):
    return torch.autocast(device.type, dtype=torch.bfloat16)


def bf16_net(policy) -> Callable:
    """The policy's network in bf16: a TorchScript graph traced under autocast when the
    policy is compiled (and the graph matches autocast around the module), else autocast
    around the module."""
    model, dev = policy.model, policy.device

    def eager(sample: Tensor, levels: Tensor, obs_cond: Tensor) -> Tensor:
        with _autocast(dev):
            return model(sample, levels, obs_cond)

    if not policy.compiled:
        return eager
    x = example_inputs(policy, 2, seed=0)
    try:
        with torch.no_grad(), warnings.catch_warnings(), _autocast(dev):
            warnings.simplefilter("ignore")  # tracer notes about shape-dependent Python ints
            graph = torch.jit.freeze(torch.jit.trace(model, x, check_trace=False).eval())
            for _ in range(2):  # the executor optimises on its first calls
                graph(*x)
        with torch.no_grad():
            if not torch.allclose(graph(*x).float(), eager(*x).float(), rtol=0.05, atol=0.05):
                return eager
    except Exception:  # noqa: BLE001 - no TorchScript autocast on this build: stay eager
        return eager
    return graph


def example_inputs(policy, batch: int, seed: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """Fixed network inputs ``(sample, levels, obs_cond)`` for ``batch`` rows."""
    c, L, dev = policy.cfg, policy.net_length, policy.device
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, L, c.action_dim, generator=g).to(dev),
            torch.randint(0, c.num_train_steps, (batch, L), generator=g).to(dev),
            torch.randn(batch, c.obs_horizon * c.frame_dim, generator=g).clamp(-1, 1).to(dev))


def _fixed_obs(policy, sessions: int, g: torch.Generator):
    """One observation per session from ``g``: a state inside the normaliser's range and, for
    a visual policy, random frames of every camera."""
    state = policy.obs_normalizer.unnormalize(torch.rand(sessions, policy.cfg.obs_dim, generator=g) * 2 - 1).to(policy.device)
    if not policy.cfg.is_visual:
        return state
    obs = policy.zero_obs(sessions)
    for k, v in obs.items():
        obs[k] = state if k == "state" else torch.randint(0, 256, v.shape, generator=g, dtype=torch.int32).to(v.dtype)
    return obs


def _episode(policy, net: Callable, sessions: int, acts: int) -> Tensor:
    """Executed raw actions ``(acts, sessions, C_a)`` of fixed sessions on fixed observations
    with ``net`` as the policy's network."""
    g = torch.Generator().manual_seed(1234)
    obs = [_fixed_obs(policy, sessions, g) for _ in range(acts)]
    saved = policy.net
    policy.net = net
    try:
        st = policy.new_state(list(range(sessions)))
        with torch.inference_mode():
            return torch.stack([policy.act(st, o)[0].float().cpu() for o in obs])
    finally:
        policy.net = saved


def check_actions(policy, fp32: Callable, bf16: Callable, sessions: int = 4, acts: int | None = None) -> dict:
    """Executed actions of ``bf16`` against ``fp32`` on the same sessions and observations:
    the largest gap in raw units and as a fraction of its dimension's range.  ``acts``
    defaults to 8 acts (RNR-DP, after laddering) or one chunk (DP)."""
    if acts is None:
        acts = 8 if policy.kind == "rnrdp" else policy.cfg.action_horizon
    a32, a16 = _episode(policy, fp32, sessions, acts), _episode(policy, bf16, sessions, acts)
    gap = (a16 - a32).abs()
    span = 2.0 / policy.action_normalizer.scale.float().cpu()  # what [-1, 1] maps to, per dimension
    rel = gap / span
    return {"max_abs": float(gap.max()), "max_rel": float(rel.max()), "mean_rel": float(rel.mean()),
            "sessions": sessions, "acts": acts, "tolerance_rel": TOLERANCE}


def _median_ms(net: Callable, x: tuple, reps: int) -> float:
    sync = torch.cuda.synchronize if x[0].is_cuda else (lambda: None)  # CUDA runs async: time the work, not the launch
    with torch.inference_mode():
        net(*x)
        sync()
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            net(*x)
            sync()
            ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def sweep(policy, fp32: Callable, bf16: Callable, max_batch: int, budget_s: float = 6.0) -> list[dict]:
    """Median forward times of both precisions at B = 1, 2, 4, ... ``max_batch`` (the last
    size always included), interleaved; fewer repetitions at big batches so the sweep
    stays within about ``budget_s``."""
    sizes, b = [], 1
    while b < max_batch:
        sizes.append(b)
        b *= 2
    sizes.append(max_batch)
    rows = []
    for b in sizes:
        x = example_inputs(policy, b, seed=b)
        one = _median_ms(fp32, x, 1) + _median_ms(bf16, x, 1)
        reps = max(3, min(9, int(budget_s / len(sizes) / max(one / 1e3, 1e-4))))
        f32, f16 = [], []
        for _ in range(reps):  # interleaved: background load hits both alike
            f32.append(_median_ms(fp32, x, 1))
            f16.append(_median_ms(bf16, x, 1))
        rows.append({"batch": b, "fp32_ms": statistics.median(f32), "bf16_ms": statistics.median(f16), "reps": reps})
    return rows


def threshold_from(rows: list[dict], min_gain: float = MIN_GAIN) -> int | None:
    """The smallest batch size from which bf16 is faster by ``min_gain`` at it and at every
    larger size measured; ``None`` if there is none."""
    found = None
    for r in reversed(rows):
        if r["bf16_ms"] <= (1 - min_gain) * r["fp32_ms"]:
            found = r["batch"]
        else:
            break
    return found


def apply_precision(policy, requested: str, max_batch: int, check: bool = True) -> PrecisionInfo:
    """Set ``policy.net`` for ``requested`` (one of :data:`PRECISIONS`) and return what was
    chosen.  ``fp32`` leaves the policy as it is."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {requested!r}")
    info = PrecisionInfo(requested=requested)
    if requested == "fp32":
        return info
    fp32 = policy.net
    bf16 = bf16_net(policy)
    if check:
        info.check = check_actions(policy, fp32, bf16)
        if not info.check["max_rel"] <= TOLERANCE:
            info.note = (f"bf16 check failed: executed actions differ from fp32 by {info.check['max_rel']:.2%} of the "
                         f"action range (tolerance {TOLERANCE:.0%}); serving fp32")
            return info
    if requested == "bf16":
        info.precision, info.bf16_from_batch = "bf16", 1
    else:
        rows = sweep(policy, fp32, bf16, max_batch)
        info.check["sweep"] = rows
        thr = threshold_from(rows)
        if thr is None:
            info.note = f"bf16 was not faster at any batch size up to {max_batch} on this machine; serving fp32"
            return info
        info.precision = "bf16" if thr == 1 else "mixed"
        info.bf16_from_batch = thr
    policy.net = MixedNet(fp32, bf16, info.bf16_from_batch)
    return info
