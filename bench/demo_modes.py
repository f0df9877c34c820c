"""How multimodal are an expert's demos: the spread of actions among near-identical
observations, for the observation-driven Relocate expert and the multimodal one, side by
side on the same seeds::

    .venv/bin/python bench/demo_modes.py [--episodes 40] [--seed 1000]

Each expert runs one episode per seed (``env.reset(seed)``, as ``rnrdp-demos adroit``
does).  Every observation (standardised per dimension over all of them) is paired with its
nearest neighbour in another episode; among pairs closer than ``--radius`` (in standard
deviations, RMS over dimensions) the action gap (RMS over the 30 joints) is reported as a
median and 90th percentile, beside the same figures for the observed expert.  A function
of the observation gives near-identical observations near-identical actions; two
strategies for one observation give some of them two actions.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def rollouts(expert: str, episodes: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    from rnrdp_sim.demos import adroit
    from rnrdp_sim.demos.adroit_relocate import RelocateMultimodalExpert, RelocateObsExpert

    env = adroit.make_task_env("Relocate")
    obs, acts, ok = [], [], 0
    for s in range(seed, seed + episodes):
        e = RelocateMultimodalExpert(env, seed=s) if expert == "multimodal" else RelocateObsExpert(env)
        ep = adroit.rollout(env, e, seed=s)
        ok += ep.success
        obs.append(np.stack(ep.observations[:-1]))  # the observation each action answered
        acts.append(np.stack(ep.actions))
    return obs, acts, ok


def near_pairs(obs: list[np.ndarray], acts: list[np.ndarray], radius: float, scale: tuple) -> np.ndarray:
    """Action gaps (RMS over joints) of nearest-neighbour pairs from different episodes
    closer than ``radius`` (RMS over standardised dimensions)."""
    mu, sd = scale
    z = [(o - mu) / sd for o in obs]
    gaps = []
    for i, zi in enumerate(z):
        others = np.concatenate([zj for j, zj in enumerate(z) if j != i])
        other_a = np.concatenate([a for j, a in enumerate(acts) if j != i])
        for t in range(0, len(zi), 2):  # every other step: neighbours one step apart are near-duplicates anyway
            d = np.sqrt(np.mean((others - zi[t]) ** 2, axis=1))
            k = int(np.argmin(d))
            if d[k] < radius:
                gaps.append(float(np.sqrt(np.mean((other_a[k] - acts[i][t]) ** 2))))
    return np.asarray(gaps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--radius", type=float, default=0.1, help="near: closer than this, in standard deviations (RMS)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    runs = {e: rollouts(e, args.episodes, args.seed) for e in ("observed", "multimodal")}
    allobs = np.concatenate([o for obs, _, _ in runs.values() for o in obs])
    scale = (allobs.mean(0), allobs.std(0) + 1e-6)  # one scale for both, so "near" means the same
    print(f"Relocate demos, {args.episodes} episodes per expert, seeds {args.seed}..{args.seed + args.episodes - 1}, "
          f"near = within {args.radius:g} SD (RMS) of an observation of another episode ({time.perf_counter() - t0:.0f} s)")
    res = {}
    for name, (obs, acts, ok) in runs.items():
        g = near_pairs(obs, acts, args.radius, scale)
        res[name] = g
        q = (f"median {np.median(g):.4f}, p90 {np.percentile(g, 90):.4f}, share > 0.02 {np.mean(g > 0.02):.1%}"
             if len(g) else "none")
        print(f"  {name:10s} success {ok}/{args.episodes}   near pairs {len(g):5d}   action gap (RMS) {q}")
    if len(res["observed"]) and len(res["multimodal"]):
        print(f"  ratio multimodal / observed: median gap {np.median(res['multimodal']) / np.median(res['observed']):.2f}x, "
              f"p90 {np.percentile(res['multimodal'], 90) / np.percentile(res['observed'], 90):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
