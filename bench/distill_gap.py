"""How close a Consistency Policy's short chains come to its teacher's DDIM-8 plans.

    .venv/bin/python bench/distill_gap.py --teacher checkpoints/relocate-dp \\
        --student runs/cp/relocate-cp --data data/adroit/rnrdp/relocate/observed-v0

On ``--windows`` observation windows of the last ``--episodes`` demos, every sampler plans
one chunk from the same noise draws (session seeds 0..N-1) and the executed actions are
compared with the teacher's DDIM-8 plan, as an RMS gap in normalised action units. The
teacher's DDIM-8 from other seeds gives the spread between two draws of the same sampler:
a gap below it is as close as sampling allows.
"""

from __future__ import annotations

import argparse

import torch

from rnrdp.checkpoint import build_policy, load_checkpoint
from rnrdp.data import load_demos
from rnrdp.train.windows import build_windows


def planned(policy, obs: torch.Tensor, seeds: list[int]) -> torch.Tensor:
    """The executed actions ``(N, T_a, C_a)`` (normalised) of one plan on windows ``obs (N, T_o, C_o)``."""
    st = policy.new_state(seeds)
    for i in range(obs.shape[1]):
        policy.observe(st, obs[:, i])
    while bool(policy.needs_forward(st).any()):
        policy.forward(st)
    return st.queue


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--teacher", required=True)
    ap.add_argument("--student", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--windows", type=int, default=256)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    teacher, student = load_checkpoint(args.teacher), load_checkpoint(args.student)
    win = build_windows(load_demos(args.data).episodes[-args.episodes:], teacher.config)
    idx = torch.randperm(len(win), generator=torch.Generator().manual_seed(0))[: args.windows]
    obs, _ = win.gather(idx)
    seeds = list(range(len(idx)))
    rows = [("teacher DDIM-8, other draws", teacher, dict(sampler="ddim", num_inference_steps=8), 10_000)]
    rows += [(f"teacher DDIM-{n}", teacher, dict(sampler="ddim", num_inference_steps=n), 0) for n in (1, 2)]
    rows += [(f"student CP-{n}", student, dict(sampler="cm", num_inference_steps=n), 0) for n in (1, 8)]
    with torch.no_grad():
        ref = planned(build_policy(teacher, sampler="ddim", num_inference_steps=8, compile=False), obs, seeds)
        print(f"RMS gap to the teacher's DDIM-8 plan, {len(seeds)} windows of the last {args.episodes} demos "
              "(normalised action units):")
        for name, ck, kw, offset in rows:
            q = planned(build_policy(ck, compile=False, **kw), obs, [s + offset for s in seeds])
            print(f"  {name:30s} {float(((q - ref) ** 2).mean().sqrt()):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
