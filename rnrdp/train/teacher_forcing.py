"""Teacher-forced rollouts: where in a demonstration a trained policy's actions go wrong.

A policy is fed one demo episode's own observations (state and camera frames) step by step
through its serving path, and its actions are compared with the demo's (mean |error| in
normalised action units).  Closed-loop failures that the loss does not show appear here:
the visual Door RNR-DP fits its demos (loss 0.0026) but its actions are off by 0.6 for the
first 50 steps, because its plan from noise is the grasp's, not the reach's.

Three measurements, each printed as one line:

* ``rollout``: one fresh session through the whole episode, the error per block of steps;
* ``fresh sessions``: a new session started at each of a few steps (its window filled from
  the demo), its first action's error and the demo step whose action it is closest to;
* ``from the demo's buffer`` (RNR-DP): the rollout again, with the relay buffer started from
  the demo's own next ``f`` actions noised at the buffer's levels instead of laddering, so a
  bad initial plan can be told from a bad relay.

Run it as::

    python -m rnrdp.train.teacher_forcing --ckpt checkpoints/door-rgb-rnrdp --data DEMOS [--episode 0] [--block 25]
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rnrdp.schedule import add_noise


def _obs(ep: Any, t: int, frames: dict[str, Tensor]) -> Any:
    state = torch.as_tensor(np.asarray(ep.obs[t], np.float32))[None]
    return {"state": state, **{k: v[t : t + 1] for k, v in frames.items()}} if frames else state


def _frames(policy: Any, ep: Any) -> dict[str, Tensor]:
    if not policy.cfg.is_visual:
        return {}
    n = len(ep.obs)
    return {k: torch.as_tensor(np.asarray(ep.images[k].read(np.arange(n)))) for k in policy.cfg.image_keys}


@torch.no_grad()
def rollout_errors(policy: Any, ep: Any, *, seed: int = 0, from_demo_buffer: bool = False) -> Tensor:
    """``(T,)`` per-step mean |action error| of one session fed ``ep``'s observations;
    ``from_demo_buffer`` (RNR-DP) starts its buffer from the demo's actions instead."""
    frames, an = _frames(policy, ep), policy.action_normalizer
    demo = an.normalize(torch.as_tensor(np.asarray(ep.actions, np.float32)))
    st = policy.new_state([seed])
    if from_demo_buffer:
        f = policy.cfg.buffer_size
        if policy.cfg.kind != "rnrdp" or len(demo) < f:
            raise ValueError("from_demo_buffer needs an RNR-DP policy and an episode of at least f steps")
        g = torch.Generator().manual_seed(seed)
        st.buffer = add_noise(policy.schedule, demo[None, :f], torch.randn(1, f, demo.shape[1], generator=g),
                              torch.arange(f)[None]).to(st.buffer)
        st.warmup = torch.zeros_like(st.warmup)
    out = [an.normalize(policy.act(st, _obs(ep, t, frames))[0])[0] for t in range(len(demo))]
    return (torch.stack(out) - demo).abs().mean(dim=1)


@torch.no_grad()
def fresh_starts(policy: Any, ep: Any, steps: list[int], *, seed: int = 0) -> list[tuple[int, float, int]]:
    """For each start step t: ``(t, first action's error, closest demo step)``."""
    frames, an = _frames(policy, ep), policy.action_normalizer
    demo = an.normalize(torch.as_tensor(np.asarray(ep.actions, np.float32)))
    rows = []
    for t in steps:
        st = policy.new_state([seed])
        for k in range(max(0, t - policy.cfg.obs_horizon + 1), t):
            policy.observe(st, _obs(ep, k, frames))
        a = an.normalize(policy.act(st, _obs(ep, t, frames))[0])[0]
        d = (demo - a).abs().mean(dim=1)
        rows.append((t, float(d[t]), int(d.argmin())))
    return rows


def _blocks(err: Tensor, block: int) -> str:
    return " ".join(f"{float(err[i : i + block].mean()):.3f}" for i in range(0, len(err), block))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rnrdp.train.teacher_forcing", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="a checkpoint (DP runs with DDIM-8)")
    p.add_argument("--data", required=True, help="its demonstrations (any rnrdp-train --data format)")
    p.add_argument("--episode", type=int, default=0, help="which demo episode")
    p.add_argument("--block", type=int, default=25, help="steps per printed error")
    p.add_argument("--starts", default="0,10,20,40", help="steps at which fresh sessions start")
    args = p.parse_args(argv)
    from rnrdp.checkpoint import CheckpointError, load_checkpoint, build_policy
    from rnrdp.data import DatasetError, load_demos

    try:
        ck = load_checkpoint(args.ckpt)
        eps = load_demos(args.data).episodes
        kw = {"sampler": "ddim", "num_inference_steps": 8} if ck.config.kind == "dp" else {}
        pol = build_policy(ck, compile=False, **kw)
        if not 0 <= args.episode < len(eps):
            raise DatasetError(f"--episode {args.episode}: the demos have {len(eps)} episodes")
        starts = [int(x) for x in args.starts.split(",") if x.strip()]
    except (CheckpointError, DatasetError, ValueError) as e:
        print(f"teacher_forcing: error: {e}", file=sys.stderr)
        return 2
    ep = eps[args.episode]
    err = rollout_errors(pol, ep)
    print(f"rollout: mean |action error| per {args.block} steps: {_blocks(err, args.block)}")
    rows = fresh_starts(pol, ep, [t for t in starts if t < len(ep.actions)])
    print("fresh sessions: " + "; ".join(f"step {t}: error {e:.3f}, closest demo step {c}" for t, e, c in rows))
    if ck.config.kind == "rnrdp" and len(ep.actions) >= ck.config.buffer_size:
        err = rollout_errors(pol, ep, from_demo_buffer=True)
        print(f"from the demo's buffer: mean |action error| per {args.block} steps: {_blocks(err, args.block)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
