"""``rnrdp-demos ms2 --env StackCube-v0 --n 300 --out DIR``: scripted-expert demos for ManiSkill2.

Runs the task's scripted expert (:mod:`rnrdp_sim.ms2_experts`) on seeds ``seed,
seed+1, ...`` until ``n`` episodes succeed (or ``--max-attempts``), and writes the
successful ones in ManiSkill's trajectory layout, ``DIR/trajectory.h5`` + ``.json``
(``traj_<i>`` groups with ``obs`` T+1 x obs_dim and ``actions`` T x act_dim; the json's
``env_info`` and ``episodes``), which ``rnrdp.data.load_demos`` and ``rnrdp-train`` read.
It prints the expert's success rate.  PushChair / TurnFaucet on the project's stand-in
models are marked so in the json (``rnrdp_assets``) and in the printed line.

Run it with the ManiSkill2 interpreter: ``.venv-ms2/bin/rnrdp-demos ms2 ...``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rnrdp_sim.demos.trajectory import collect, write_trajectory


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="StackCube-v0", help="StackCube-v0, TurnFaucet or PushChair (or their env ids)")
    parser.add_argument("--n", type=int, default=300, help="successful demos to collect")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--max-attempts", type=int, default=None, help="give up after this many episodes (default 2*n + 20)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _write(out: Path, spec, env, eps: list[dict], assets: str | None, attempts: int) -> Path:
    return write_trajectory(out, spec.env_id, env, eps, "rnrdp_sim.ms2_experts", {
        "rnrdp_assets": assets, "rnrdp_expert": {"attempts": attempts, "successes": len(eps)}})


def run(args: argparse.Namespace) -> int:
    from rnrdp_sim.envs import EnvUnavailable, make_env, resolve_env

    if args.n < 1:
        print("rnrdp-demos ms2: --n must be >= 1", file=sys.stderr)
        return 2
    try:
        spec = resolve_env(args.env)
        if spec.family != "maniskill2":
            print(f"rnrdp-demos ms2: {spec.env_id} is not a ManiSkill2 task (StackCube-v0, TurnFaucet, PushChair)",
                  file=sys.stderr)
            return 2
        env = make_env(spec)
    except EnvUnavailable as e:
        print(f"rnrdp-demos ms2: {e}", file=sys.stderr)
        return 3
    from rnrdp_sim.ms2_experts import expert_for

    max_attempts = args.max_attempts if args.max_attempts is not None else 2 * args.n + 20
    eps, attempts, secs = collect(env, expert_for(env), spec.name, args.n, args.seed, max_attempts, not args.no_progress)
    assets = getattr(env, "assets", None)
    env.close()
    label = f" on {assets}" if assets == "stand-in assets" else ""
    print(f"[demos] {spec.env_id} scripted expert{label}: {len(eps)}/{attempts} successful "
          f"({len(eps) / max(attempts, 1):.1%}) in {secs:.1f} s", file=sys.stderr)
    if not eps:
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    path = _write(args.out, spec, env, eps, assets, attempts)
    print(str(path))
    return 0 if len(eps) >= args.n else 1
