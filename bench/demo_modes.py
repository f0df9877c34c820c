"""Two modes for one observation: the Relocate multimodal expert against the observed one,
on the same seeds::

    .venv/bin/python bench/demo_modes.py [--starts 20] [--seed 1000]

For every start (``env.reset(seed)``) the multimodal expert runs twice, with expert seeds
whose first draw sends the approach to opposite sides; the observed expert runs twice too.
Printed, per expert: the action gap at the shared first observation (RMS over the 30
joints), how far the two episodes part (the largest gap of the palm-ball vector in the
first 150 steps, m), and the successes.  A function of the observation gives one action
and one path per start; two strategies give two.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def first_side(env, obs, seed: int) -> int:
    from rnrdp_sim.demos.adroit_relocate import RelocateMultimodalExpert

    e = RelocateMultimodalExpert(env, seed=seed)
    e.reset(obs)
    e.plan(obs)
    return e.sides[0][1]


def pair(env, start: int, expert: str) -> tuple[float, float, int]:
    """(action gap at the first observation, largest palm-ball gap in 150 steps, successes)."""
    from rnrdp_sim.demos import adroit
    from rnrdp_sim.demos.adroit_relocate import RelocateMultimodalExpert, RelocateObsExpert

    if expert == "multimodal":
        obs0, _ = env.reset(seed=start)
        seeds: dict[int, int] = {}
        s = 0
        while len(seeds) < 2:
            seeds.setdefault(first_side(env, obs0, s), s)
            s += 1
        experts = [RelocateMultimodalExpert(env, seed=seeds[1]), RelocateMultimodalExpert(env, seed=seeds[-1])]
    else:
        experts = [RelocateObsExpert(env), RelocateObsExpert(env)]
    a, b = (adroit.rollout(env, e, seed=start) for e in experts)
    oa, ob = np.stack(a.observations), np.stack(b.observations)
    assert np.array_equal(oa[0], ob[0])
    gap = float(np.sqrt(np.mean((a.actions[0] - b.actions[0]) ** 2)))
    part = float(np.abs(oa[:150, 30:33] - ob[:150, 30:33]).max())
    return gap, part, int(a.success) + int(b.success)


def main(argv=None) -> int:
    from rnrdp_sim.demos import adroit

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args(argv)
    env = adroit.make_task_env("Relocate")
    t0 = time.perf_counter()
    rows = {e: [pair(env, s, e) for s in range(args.seed, args.seed + args.starts)] for e in ("observed", "multimodal")}
    print(f"Relocate, {args.starts} starts (seeds {args.seed}..{args.seed + args.starts - 1}), two episodes per start "
          f"and expert ({time.perf_counter() - t0:.0f} s)")
    for name, r in rows.items():
        gap, part, ok = (np.array(x) for x in zip(*r))
        print(f"  {name:10s} action gap at the first observation: median {np.median(gap):.4f} (max {gap.max():.4f})   "
              f"paths part by: median {np.median(part) * 100:.1f} cm   success {ok.sum()}/{2 * len(r)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
