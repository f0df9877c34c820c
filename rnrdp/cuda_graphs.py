"""The RNR-DP relay step captured as CUDA graphs, one per batch bucket.

At the batch sizes a policy server sees, a GPU forward is a few hundred kernel launches
of a few microseconds' work each: the launches, not the arithmetic, set the time.  A CUDA
graph replays the whole relay step -- the device-side noise (:func:`rnrdp.noise.draw_hashed`),
the network (fp32 or bf16, whatever ``policy.net`` does at that batch size) and the DDPM
step -- as one launch.

A graph has fixed shapes, so batches are padded up to a bucket: 1, 2, 4, ... up to the
first power of two >= ``max_batch``.  The padding rows are zeros (seed 0, counter 0) and
their results are dropped; every row of a forward is computed independently of the
others, so padding changes no session's actions.  A batch above the largest bucket, or a
bucket whose capture failed, runs the same step uncaptured.

:class:`BucketedRelayStep` holds the bucketing and the static buffers; with
``capture=False`` it runs the same padded step without graphs, which is how the padding is
tested on machines without CUDA.
"""

from __future__ import annotations

import logging
import threading
import torch
from torch import Tensor

from rnrdp import noise

log = logging.getLogger("rnrdp")


def buckets(max_batch: int) -> list[int]:
    """``[1, 2, 4, ..., 2^k]`` with ``2^k`` the first power of two >= ``max_batch``."""
    out = [1]
    while out[-1] < max_batch:
        out.append(out[-1] * 2)
    return out


class BucketedRelayStep:
    """``(buffer, obs_cond, seed, counter) -> (denoised buffer, tail noise)`` for a relay
    policy, padded to a bucket and (``capture``) replayed from that bucket's CUDA graph.
    The step noise is draw ``counter`` and the tail draw ``counter + 1`` of each session's
    hashed stream, exactly as :meth:`rnrdp.relay.RelayPolicy._relay_outputs` draws them
    uncaptured."""

    def __init__(self, policy, max_batch: int, capture: bool = True):
        self.policy = policy
        self.sizes = buckets(max_batch)
        self.capture = capture
        self._slots: dict[int, tuple] = {}  # bucket -> (graph or None, static inputs, outputs)
        self._lock = threading.Lock()  # the static buffers are shared: one replay at a time

    def bucket(self, batch: int) -> int | None:
        return next((n for n in self.sizes if n >= batch), None)

    def _body(self, buffer: Tensor, obs_cond: Tensor, seed: Tensor, counter: Tensor) -> tuple[Tensor, Tensor]:
        pol = self.policy
        f, ca = pol.cfg.buffer_size, pol.cfg.action_dim
        step_noise = noise.draw_hashed(seed, counter, (f, ca))
        tail = noise.draw_hashed(seed, counter + 1, (1, ca))
        return pol.relay_step(buffer, obs_cond, step_noise), tail

    def _static(self, n: int) -> dict[str, Tensor]:
        c, dev = self.policy.cfg, self.policy.device
        return dict(
            buffer=torch.zeros(n, c.buffer_size, c.action_dim, device=dev),
            obs_cond=torch.zeros(n, c.obs_horizon * c.frame_dim, device=dev),
            seed=torch.zeros(n, dtype=torch.long, device=dev),
            counter=torch.zeros(n, dtype=torch.long, device=dev),
        )

    def _slot(self, n: int) -> tuple:
        slot = self._slots.get(n)
        if slot is None:
            slot = self._slots[n] = self._make(n)
        return slot

    def _make(self, n: int) -> tuple:
        # Static buffers and capture outside inference mode: normal tensors may be filled in
        # place under inference mode (the server) and under no_grad (Policy.act) alike,
        # inference tensors only under inference mode.
        with torch.inference_mode(False), torch.no_grad():
            return self._make_normal(n)

    def warm(self) -> None:
        """Capture every bucket now (at load) rather than on its first forward."""
        with self._lock:
            for n in self.sizes:
                self._slot(n)

    def _make_normal(self, n: int) -> tuple:
        static = self._static(n)
        if not self.capture:
            return None, static, None
        try:
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):  # warm-up off the capture: allocator, TorchScript's first runs
                for _ in range(3):
                    self._body(**static)
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                outs = self._body(**static)
            return graph, static, outs
        except Exception:  # noqa: BLE001 - this bucket runs uncaptured, everyone keeps being served
            log.exception("CUDA graph capture failed for batch bucket %d; that bucket runs without a graph", n)
            return None, static, None

    def __call__(self, buffer: Tensor, obs_cond: Tensor, seed: Tensor, counter: Tensor) -> tuple[Tensor, Tensor]:
        b = buffer.shape[0]
        n = self.bucket(b)
        dev = self.policy.device
        if n is None:  # beyond the largest bucket: the same step, unpadded
            return self._body(buffer, obs_cond, seed.to(dev), counter.to(dev))
        with self._lock:
            graph, st, outs = self._slot(n)
            _fill(st["buffer"], buffer, b)
            _fill(st["obs_cond"], obs_cond, b)
            _fill(st["seed"], seed, b)
            _fill(st["counter"], counter, b)
            if graph is None:
                out, tail = self._body(**st)
            else:
                graph.replay()
                out, tail = outs
            return out[:b].clone(), tail[:b].clone()  # the graph's outputs are overwritten by its next replay


def _fill(dst: Tensor, src: Tensor, b: int) -> None:
    """Rows ``[:b]`` of the static input from ``src``, the padding rows zero."""
    dst[:b].copy_(src, non_blocking=True)
    if b < dst.shape[0]:
        dst[b:].zero_()


def attach(policy, max_batch: int) -> bool:
    """Give a relay policy on CUDA its bucketed graphs (see the module docstring); whether
    it did (not for DP, nor off CUDA)."""
    if policy.kind != "rnrdp" or policy.device.type != "cuda" or not torch.cuda.is_available():
        return False
    if hasattr(policy, "lookahead"):  # it emits a slot's estimate, which the graphs do not return
        return False
    policy.graphs = BucketedRelayStep(policy, max_batch, capture=True)
    policy.graphs.warm()
    return True
