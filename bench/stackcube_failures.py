"""How a StackCube-v1 checkpoint fails: where each episode's stages stopped, and whether cube A
was let go before it reached cube B.

    .venv/bin/python bench/stackcube_failures.py --ckpt checkpoints/stackcube-rnrdp --episodes 100 --seed 1000
    .venv/bin/python bench/stackcube_failures.py --ckpt checkpoints/stackcube-dp:ddim8 --json out.json

Per episode: whether A was ever grasped and ever on B (ManiSkill3's own stage flags in the
step's ``info``), how often the grasp ended while A was not on B (a release on the way), the
gripper command of every step that began with A held and not on B, and where A ended
relative to B.  The gripper command is the action's last entry (``pd_ee_delta_pos``: -1
closes, +1 opens).  Episode ``i`` uses seed ``seed + i`` for the env and its session, as
``rnrdp-client eval`` does.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def trace(policy, spec, seeds, torch) -> list[dict]:
    """Lock-step episodes -> one record per episode."""
    from rnrdp_sim.envs import make_env
    from rnrdp_sim.inprocess import run_group

    recs = [dict(grasped=False, on_b=False, releases=0, held=False, carry_cmds=[], end=None) for _ in seeds]
    envs: list = []

    def make(sp):
        env = make_env(sp)
        i, step = len(envs), env.step
        envs.append(env)

        def stepped(a, step=step, r=recs[i]):
            if r["held"] and not r["on_b"]:  # a step taken while carrying A
                r["carry_cmds"].append(float(a[-1]))
            return step(a)

        env.step = stepped
        return env

    def on_step(i, t, out):
        r, f = recs[i], out.flags
        g = bool(f.get("is_cubeA_grasped", False))
        if r["held"] and not g and not r["on_b"]:
            r["releases"] += 1
        r["held"] = g
        r["grasped"] |= g
        r["on_b"] |= bool(f.get("is_cubeA_on_cubeB", False))
        if out.terminated or out.truncated:  # the episode's last step: where A ended
            u = envs[i]._env.unwrapped  # the ManiSkill3 env under the adapter
            r["end"] = [float(x) for x in (u.cubeA.pose.p - u.cubeB.pose.p).reshape(-1)[:3]]

    res = run_group(policy, spec, make, seeds, torch, on_step=on_step)
    for r, (ok, _, _) in zip(recs, res):
        r["success"] = bool(ok)
    return recs


def summarise(recs: list[dict]) -> dict:
    lost = [r for r in recs if r["grasped"] and not r["on_b"]]
    early = [r for r in lost if r["releases"] > 0]
    cmds = np.array([c for r in recs for c in r["carry_cmds"]])
    return {
        "episodes": len(recs),
        "grasped": sum(r["grasped"] for r in recs),
        "on_b": sum(r["on_b"] for r in recs),
        "success": sum(r["success"] for r in recs),
        "grasped_never_on_b": len(lost),
        "released_before_b": len(early),
        "released_before_b_with_open_cmd": sum(bool(r["carry_cmds"]) and max(r["carry_cmds"]) > 0 for r in early),
        "released_before_b_peak_cmd_median": float(np.median([max(r["carry_cmds"]) for r in early if r["carry_cmds"]]))
        if early else None,
        "end_xy_mm_never_on_b_median": float(np.median([1000 * np.hypot(*r["end"][:2]) for r in lost])) if lost else None,
        "on_b_not_success": sum(r["on_b"] and not r["success"] for r in recs),
        "carry_steps": int(cmds.size),
        "carry_open_cmd_frac": float((cmds > 0).mean()) if cmds.size else None,
        "carry_cmd_p99": float(np.quantile(cmds, 0.99)) if cmds.size else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True, help="PATH[:SAMPLER], as rnrdp-client eval takes it")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--max-steps", type=int, help="episode length (default: the checkpoint's)")
    ap.add_argument("--json", help="also write the summary and the episodes here")
    args = ap.parse_args()
    import torch

    from rnrdp.checkpoint import build_policy, load_checkpoint
    from rnrdp_server.config import parse_sampler
    from rnrdp_sim.envs import resolve_env
    from rnrdp_sim.inprocess import parse_ckpt_arg

    path, sampler = parse_ckpt_arg(args.ckpt)
    ck = load_checkpoint(path)
    kw = parse_sampler(sampler).policy_kwargs() if sampler else {}
    policy = build_policy(ck, device="cpu", compile=True, **kw)
    spec = resolve_env("StackCube", max_episode_steps=args.max_steps or ck.config.max_episode_steps)
    if ck.config.env_id != spec.env_id:
        print(f"stackcube_failures: {path} is a {ck.config.env_id} checkpoint, not StackCube-v1", file=sys.stderr)
        return 2
    recs = trace(policy, spec, list(range(args.seed, args.seed + args.episodes)), torch)
    summary = {"ckpt": args.ckpt, **summarise(recs)}
    print(json.dumps(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary, "episodes": recs}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
