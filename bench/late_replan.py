"""Late re-plans in lock-step: how a chunked policy fares when each plan's reply is ``h`` steps late.

    .venv/bin/python bench/late_replan.py --env Relocate --episodes 50 --seed 1000 --hold 0,3 \\
        --models dp=runs/mm12k/relocate-mm-dp:ddim8,sdp=runs/sdp/relocate-mm-sdp:ddim8

In real time, a reply that costs several NFEs arrives late, and the simulator holds the last
action meanwhile. This replays that deterministically, without a clock. Whenever an act
costs ``--late-nfe`` NFEs or more (a plan), the env first steps ``h`` times with the
previous action. Then the plan's first action is applied, and its queue runs on from
there, ``h`` steps later than planned. Acts that cost fewer NFEs (RNR-DP's relay step, a
queued action) are on time. Prints success per model and hold, with 95% Wilson intervals,
all episodes batched per model.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from rnrdp.checkpoint import build_policy, load_checkpoint
from rnrdp_sim.inprocess import _env_factory, batch_obs, parse_ckpt_arg
from rnrdp_sim.envs import resolve_env
from rnrdp_sim.metrics import wilson_interval
from rnrdp_server.config import parse_sampler


def run(policy, spec, make, seeds: list[int], hold: int, late_nfe: int, envs: list | None = None) -> tuple[int, int]:
    """``(successes, acts)`` over ``seeds`` (one lock-step group) with every plan ``hold``
    steps late; ``acts`` counts the observations the policy answered (a held step has none).
    ``envs``: one env per seed to reuse (reset by its seed here, left open), else made and closed."""
    own = envs is None
    envs = [make(spec) for _ in seeds] if own else envs
    try:
        obs = [e.reset(s) for e, s in zip(envs, seeds)]
        state = policy.new_state(seeds)
        n = len(seeds)
        done, ok = np.zeros(n, bool), np.zeros(n, bool)
        last = [None] * n
        acts = 0
        while not done.all():
            actions, nfe = policy.act(state, batch_obs(obs, torch))
            actions = actions.numpy()
            acts += int((~done).sum())
            for i, env in enumerate(envs):
                late = hold if (last[i] is not None and int(nfe[i]) >= late_nfe) else 0
                for a in [last[i]] * late + [actions[i]]:
                    if done[i]:
                        break
                    out = env.step(a)
                    obs[i] = out.obs
                    ok[i] |= bool(out.success)
                    done[i] = out.terminated or out.truncated
                last[i] = actions[i]
        return int(ok.sum()), acts
    finally:
        for e in envs if own else ():
            e.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default=None, help="task (default: each checkpoint's)")
    ap.add_argument("--models", required=True, help="NAME=CKPT[:SAMPLER],...")
    ap.add_argument("--hold", default="0,3", help="steps each plan is late, comma-separated (default 0,3)")
    ap.add_argument("--late-nfe", type=int, default=2, help="an act costing this many NFEs or more is late (default 2)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    holds = [int(h) for h in args.hold.split(",")]
    seeds = list(range(args.seed, args.seed + args.episodes))
    print(f"late re-plans: {args.episodes} episodes from seed {args.seed}; a plan (>= {args.late_nfe} NFE) "
          "holds the last action for h steps first")
    print(f"{'model':12s} " + " ".join(f"{'h = ' + str(h):>20s}" for h in holds))
    for item in args.models.split(","):
        name, spec_s = item.split("=", 1)
        path, sampler = parse_ckpt_arg(spec_s)
        ck = load_checkpoint(path)
        kw = parse_sampler(sampler).policy_kwargs() if sampler else {}
        policy = build_policy(ck, device="cpu", compile=True, **kw)
        spec = resolve_env(args.env or ck.config.env_id, max_episode_steps=ck.config.max_episode_steps)
        make = _env_factory(policy, spec, None, None, None)
        cells = []
        for h in holds:
            k, _ = run(policy, spec, make, seeds, h, args.late_nfe)
            lo, hi = wilson_interval(k, len(seeds))
            cells.append(f"{100 * k / len(seeds):.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
        print(f"{name:12s} " + " ".join(f"{c:>20s}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
