"""Noise levels for a training batch, as pure tensor functions.

RNR-DP levels are per slot, ``(B, f)``:

* ``linear``  -- ``[0, 1, ..., f-1]``, the relay buffer's inference layout;
* ``random``  -- every slot uniform in ``[0, f)``;
* ``mixture`` -- linear with probability ``p_linear`` (0.4), random otherwise;
* ``chunkwise`` -- Streaming Diffusion Policy's scheme on the relay's ``f`` levels (the
  paper's appendix ablation): slots in chunks of ``chunk``, one level per chunk, a
  ``p_linear`` share of the rows on the chunk ladder and the rest independent per chunk
  (:func:`sdp_levels`).  With ``chunk = 1`` it is the mixture again, which is the paper's
  point: the mixture is the chunk-wise scheme at chunk size 1.

``p_ladder`` (0 by default, not in the paper) replaces that share of the rows with a
laddering pattern ``max(j, w)``, ``w`` uniform in ``[1, f)``: the labels a
``ladder-matched`` session's warm-up steps see (``rnrdp.relay``), whose top-level slots
carry no signal, so the plan must come from the observation.  Nothing extra is drawn when
it is 0, so existing recipes keep their random streams.

``per="sample"`` draws the choice for every sample (the paper's Algorithm 2);
``per="batch"`` draws one level vector for the whole batch (the authors' release).
Diffusion Policy uses one level per chunk, broadcast over its ``T_p`` slots.  Streaming
Diffusion Policy uses one level per chunk of ``T_a`` slots (:func:`sdp_levels`).
"""

from __future__ import annotations

import torch
from torch import Tensor


def rnrdp_levels(
    batch: int, f: int, schedule: str, p_linear: float, per: str, generator: torch.Generator | None = None,
    p_ladder: float = 0.0, chunk: int = 8,
) -> Tensor:
    """``(batch, f)`` long levels; ``chunk`` is read by ``chunkwise`` only."""
    rows = batch if per == "sample" else 1
    linear = torch.arange(f).expand(rows, f)
    random = torch.randint(0, f, (rows, f), generator=generator)
    if schedule == "linear":
        levels = linear
    elif schedule == "random":
        levels = random
    elif schedule == "mixture":
        pick_linear = torch.rand(rows, 1, generator=generator) < p_linear
        levels = torch.where(pick_linear, linear, random)
    elif schedule == "chunkwise":
        if chunk < 1 or f % chunk:
            raise ValueError(f"chunkwise: the chunk ({chunk}) must divide f ({f})")
        levels = sdp_levels(rows, f, chunk, f, generator, p_ladder=p_linear)
    else:
        raise ValueError(f"schedule must be mixture|linear|random|chunkwise, got {schedule!r}")
    if per not in ("sample", "batch"):
        raise ValueError(f"per must be sample|batch, got {per!r}")
    if p_ladder > 0 and f > 1:
        pick = torch.rand(rows, 1, generator=generator) < p_ladder
        w = torch.randint(1, f, (rows, 1), generator=generator)
        levels = torch.where(pick, torch.maximum(linear, w), levels)
    return levels.expand(batch, f).clone()


def dp_levels(batch: int, horizon: int, num_train_steps: int, generator: torch.Generator | None = None) -> Tensor:
    """``(batch, T_p)`` long: one level per chunk."""
    t = torch.randint(0, num_train_steps, (batch, 1), generator=generator)
    return t.expand(batch, horizon).clone()


SDP_P_LADDER = 1 / 3  # SDP's paper: a third of the samples on the chunk ladder, two thirds independent


def sdp_levels(batch: int, horizon: int, chunk: int, num_train_steps: int, generator: torch.Generator | None = None,
               p_ladder: float = SDP_P_LADDER) -> Tensor:
    """``(batch, T_p)`` long, constant over each chunk of ``chunk`` (``T_a``) slots.

    With ``h = T_p / T_a`` chunks and ``s = K / h`` levels per chunk: a ``p_ladder`` share of
    the rows get the ladder ``c s + u`` (``u`` uniform in ``[0, s)``, one per row), every
    layout a plan of :class:`rnrdp.sdp.StreamingPolicy` passes through; the others draw each
    chunk's level uniformly in ``[0, K)`` (which covers the warm-up's layouts too)."""
    h = horizon // chunk
    s = num_train_steps // h
    ladder = torch.arange(h) * s + torch.randint(0, s, (batch, 1), generator=generator)
    independent = torch.randint(0, num_train_steps, (batch, h), generator=generator)
    pick = torch.rand(batch, 1, generator=generator) < p_ladder
    return torch.where(pick, ladder, independent).repeat_interleave(chunk, dim=1)
