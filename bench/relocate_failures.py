"""How a Relocate checkpoint fails: for each failed episode, whether the hand stalled at the
ball or lost it, and whether the failure comes back under other policy-noise seeds.

    .venv/bin/python bench/relocate_failures.py --ckpt checkpoints/relocate-rnrdp --seed 1000 --episodes 100
    .venv/bin/python bench/relocate_failures.py --ckpt checkpoints/relocate-dp:ddim8 --reseeds 0

Relocate's 39-dim observation ends with palm - ball, palm - target and ball - target (3 each),
so the trace needs no simulator internals.  Episode ``i`` uses env seed ``seed + i``; its
policy session uses the same seed, as ``rnrdp-client --ckpt`` does, and each reseed adds
``100000 * k`` to the session seed only (the same balls and targets, other noise).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

STALL_M = 0.06  # palm within this of the ball at the end: it reached the ball and stayed


def run(policy, spec, env_seeds, policy_seeds, torch):
    """Lock-step episodes -> (success (n,), palm-ball (n, T), ball-target (n, T))."""
    from rnrdp_sim.envs import make_env
    from rnrdp_sim.inprocess import run_group

    n, T = len(env_seeds), spec.max_episode_steps
    palm_ball, ball_target = np.zeros((n, T)), np.zeros((n, T))

    def trace(i, t, out):
        palm_ball[i, t] = np.linalg.norm(out.obs[30:33])
        ball_target[i, t] = np.linalg.norm(out.obs[36:39])

    res = run_group(policy, spec, make_env, env_seeds, torch, policy_seeds=policy_seeds, on_step=trace)
    return np.array([ok for ok, _, _ in res]), palm_ball, ball_target


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True, help="PATH[:SAMPLER] of a Relocate checkpoint")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--reseeds", type=int, default=2, help="reruns of each failed episode with other session seeds")
    args = ap.parse_args()

    import torch

    from rnrdp.checkpoint import build_policy, load_checkpoint
    from rnrdp_server.config import parse_sampler
    from rnrdp_sim.envs import resolve_env
    from rnrdp_sim.inprocess import parse_ckpt_arg

    torch.set_num_threads(1)
    path, sampler = parse_ckpt_arg(args.ckpt)
    ck = load_checkpoint(path)
    if ck.config.env_id != "AdroitHandRelocate-v1":
        print(f"relocate_failures: {path} is a {ck.config.env_id} checkpoint, not Relocate", file=sys.stderr)
        return 2
    kw = parse_sampler(sampler).policy_kwargs() if sampler else {}
    policy = build_policy(ck, device="cpu", compile=True, **kw)
    spec = resolve_env(ck.config.env_id, max_episode_steps=ck.config.max_episode_steps)
    seeds = list(range(args.seed, args.seed + args.episodes))
    ok, pb, bt = run(policy, spec, seeds, seeds, torch)
    failed = [s for s, o in zip(seeds, ok) if not o]
    print(f"{args.ckpt}: {int(ok.sum())}/{len(seeds)} succeeded; failed seeds {failed}")
    stalls = 0
    for i in np.flatnonzero(~ok):
        stall = pb[i, -1] < STALL_M
        stalls += stall
        mode = "stalled at the ball" if stall else "lost the ball"
        print(f"  seed {seeds[i]}: {mode} (palm-ball at the end {pb[i, -1]:.3f} m, ball-target "
              f"step 200 / end {bt[i, 200]:.2f} / {bt[i, -1]:.2f} m)")
    if failed:
        print(f"  {stalls} of {len(failed)} stalled at the ball, {len(failed) - stalls} lost it")
    again = total = 0
    for k in range(1, args.reseeds + 1):
        if not failed:
            break
        ok_k, _, _ = run(policy, spec, failed, [s + 100000 * k for s in failed], torch)
        again += int((~ok_k).sum())
        total += len(failed)
        print(f"  session seeds +{100000 * k}: failed again {[s for s, o in zip(failed, ok_k) if not o]}")
    if total:
        print(f"  {again} of {total} reruns with other policy noise failed again")
    return 0


if __name__ == "__main__":
    sys.exit(main())
