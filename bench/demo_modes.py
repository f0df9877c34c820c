"""Two modes for one observation: an Adroit task's multimodal expert against the observed
one, on the same seeds::

    .venv/bin/python bench/demo_modes.py [--env Relocate|Door|Hammer] [--starts 20] [--seed 1000]

For every start (``env.reset(seed)``) the multimodal expert runs twice, with expert seeds
whose first draw sends the approach to opposite sides; the observed expert runs twice too.
Printed, per expert: the action gap at the shared first observation (RMS over the joints),
how far the two episodes part (the largest gap, over the first steps, of the observation's
palm-ball vector on Relocate or palm position on Door and Hammer, m), and the successes.  A function
of the observation gives one action and one path per start; two strategies give two.
"""

from __future__ import annotations

import argparse
import importlib
import time

import numpy as np

# task -> (observed expert, multimodal expert, obs slice whose gap measures the parting, steps)
TASKS = {
    "Relocate": ("adroit_relocate:RelocateObsExpert", "adroit_relocate:RelocateMultimodalExpert", slice(30, 33), 150),
    "Door": ("adroit_door:DoorObsExpert", "adroit_door:DoorMultimodalExpert", slice(29, 32), 100),
    "Hammer": ("adroit_hammer:HammerObsExpert", "adroit_hammer:HammerMultimodalExpert", slice(33, 36), 80),
}


def _cls(spec: str):
    mod, name = spec.split(":")
    return getattr(importlib.import_module(f"rnrdp_sim.demos.{mod}"), name)


def first_side(cls, env, obs, seed: int) -> int:
    """The side the multimodal expert seeded ``seed`` draws for its first approach."""
    e = cls(env, seed=seed)
    e.reset(obs)
    e.act(obs)
    return e.sides[0][1]  # (segment, side)


def pair(env, task: str, start: int, expert: str) -> tuple[float, float, int]:
    """(action gap at the first observation, largest gap of the parting slice, successes)."""
    from rnrdp_sim.demos import adroit

    observed, multimodal, cut, steps = TASKS[task]
    if expert == "multimodal":
        cls = _cls(multimodal)
        obs0, _ = env.reset(seed=start)
        seeds: dict[int, int] = {}
        s = 0
        while len(seeds) < 2:
            seeds.setdefault(first_side(cls, env, obs0, s), s)
            s += 1
        experts = [cls(env, seed=seeds[1]), cls(env, seed=seeds[-1])]
    else:
        experts = [_cls(observed)(env), _cls(observed)(env)]
    a, b = (adroit.rollout(env, e, seed=start) for e in experts)
    oa, ob = np.stack(a.observations), np.stack(b.observations)
    assert np.array_equal(oa[0], ob[0])
    gap = float(np.sqrt(np.mean((a.actions[0] - b.actions[0]) ** 2)))
    part = float(np.abs(oa[:steps, cut] - ob[:steps, cut]).max())
    return gap, part, int(a.success) + int(b.success)


def main(argv=None) -> int:
    from rnrdp_sim.demos import adroit

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", choices=sorted(TASKS), default="Relocate")
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args(argv)
    env = adroit.make_task_env(args.env)
    t0 = time.perf_counter()
    rows = {e: [pair(env, args.env, s, e) for s in range(args.seed, args.seed + args.starts)]
            for e in ("observed", "multimodal")}
    print(f"{args.env}, {args.starts} starts (seeds {args.seed}..{args.seed + args.starts - 1}), two episodes per "
          f"start and expert ({time.perf_counter() - t0:.0f} s)")
    for name, r in rows.items():
        gap, part, ok = (np.array(x) for x in zip(*r))
        print(f"  {name:10s} action gap at the first observation: median {np.median(gap):.4f} (max {gap.max():.4f})   "
              f"paths part by: median {np.median(part) * 100:.1f} cm   success {ok.sum()}/{2 * len(r)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
