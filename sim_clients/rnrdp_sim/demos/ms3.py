"""``rnrdp-demos ms3 --env RollBall --n 500 --out DIR``: scripted-expert demos for ManiSkill3.

Runs the task's scripted expert (:mod:`rnrdp_sim.ms3_experts`, which acts on the state
observation alone) on seeds ``seed, seed+1, ...`` until ``n`` episodes succeed (or
``--max-attempts``), and writes the successful ones in ManiSkill's trajectory layout,
``DIR/trajectory.h5`` + ``.json``, which ``rnrdp.data.load_demos`` and ``rnrdp-train``
read.  It prints the expert's success rate and demos per second.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rnrdp_sim.demos.trajectory import collect as collect_episodes
from rnrdp_sim.demos.trajectory import write_trajectory


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="RollBall", help="RollBall or PushT (or their env ids)")
    parser.add_argument("--n", type=int, default=500, help="successful demos to collect")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--max-attempts", type=int, default=None, help="give up after this many episodes (default 2*n + 20)")
    parser.add_argument("--perturb", type=float, default=0.0,
                        help="DART-style: execute the expert's action plus Gaussian noise of this std (the clean "
                             "action is recorded), default 0")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def collect(env, spec, n: int, seed: int, max_attempts: int, progress: bool,
            perturb: float = 0.0) -> tuple[list[dict], int, float]:
    """Expert episodes from ``seed`` on until ``n`` succeed or ``max_attempts`` ran:
    (successful episodes, attempts, seconds)."""
    from rnrdp_sim.ms3_experts import expert_for

    return collect_episodes(env, expert_for(spec.env_id, env), spec.name, n, seed, max_attempts, progress, perturb)


def write(out: Path, spec, env, eps: list[dict], attempts: int, expert: str, perturb: float = 0.0) -> Path:
    """``out/trajectory.h5`` + ``.json`` (ManiSkill's layout) for the successful ``eps``."""
    return write_trajectory(out, spec.env_id, env, eps, expert, {
        "expert": expert, "rnrdp_expert": {"attempts": attempts, "successes": len(eps), "perturb": perturb}},
        env_kwargs={"sim_backend": "cpu"})


def run(args: argparse.Namespace) -> int:
    from rnrdp_sim.envs import EnvUnavailable, make_env, resolve_env
    from rnrdp_sim.ms3_experts import _EXPERTS

    if args.n < 1:
        print(f"rnrdp-demos ms3: --n must be >= 1, got {args.n}", file=sys.stderr)
        return 2
    if not 0.0 <= args.perturb <= 1.0:
        print(f"rnrdp-demos ms3: --perturb must be in [0, 1], got {args.perturb}", file=sys.stderr)
        return 2
    try:
        spec = resolve_env(args.env)
    except EnvUnavailable as e:
        print(f"rnrdp-demos ms3: {e}", file=sys.stderr)
        return 2
    if spec.env_id not in _EXPERTS:
        print(f"rnrdp-demos ms3: no scripted expert for {spec.env_id!r} (there are: {', '.join(_EXPERTS)})",
              file=sys.stderr)
        return 2
    try:
        env = make_env(spec)
    except EnvUnavailable as e:
        print(f"rnrdp-demos ms3: {e}", file=sys.stderr)
        return 3
    max_attempts = args.max_attempts if args.max_attempts is not None else 2 * args.n + 20
    try:
        eps, attempts, secs = collect(env, spec, args.n, args.seed, max_attempts, not args.no_progress,
                                      args.perturb)
    finally:
        env.close()
    print(f"[demos] {spec.env_id} scripted expert: {len(eps)}/{attempts} successful "
          f"({len(eps) / max(attempts, 1):.1%}) in {secs:.1f} s ({len(eps) / max(secs, 1e-9):.2f} demos/s)",
          file=sys.stderr)
    if not eps:
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    cls = _EXPERTS[spec.env_id]
    path = write(args.out, spec, env, eps, attempts, f"{cls.__module__}:{cls.__name__}", args.perturb)
    print(str(path))
    return 0 if len(eps) >= args.n else 1


# ----------------------------------------------------------------------------
# The learnability check's view of these tasks (rnrdp_sim.demos.learnability)
# ----------------------------------------------------------------------------
TASKS = {
    "RollBall": dict(env_id="RollBall-v1", control_mode="pd_ee_delta_pos",
                     expert="rnrdp_sim.ms3_experts:RollBallExpert"),
    "PushT": dict(env_id="PushT-v1", control_mode="pd_ee_delta_pose",
                  expert="rnrdp_sim.ms3_experts:PushTExpert"),
}


class GymView:
    """gymnasium's ``reset(seed=) -> (obs, info)`` / ``step -> (obs, r, term, trunc, info)``
    on a :class:`~rnrdp_sim.envs.ManiSkill3Env` (numpy obs, ``info["success"]``)."""

    def __init__(self, env):
        self.env = env

    def reset(self, seed: int | None = None):
        return self.env.reset(int(seed or 0)), {}

    def step(self, action):
        out = self.env.step(self.env.clip(action))
        return out.obs, out.reward, out.terminated, out.truncated, {"success": out.success}

    def close(self) -> None:
        self.env.close()


def make_task_env(task: str) -> GymView:
    from rnrdp_sim.envs import make_env, resolve_env

    return GymView(make_env(resolve_env(TASKS[task]["env_id"])))


def expert_successes(task: str, seeds, expert_factory) -> list[bool]:
    """The expert's success on each of ``seeds`` (``expert_factory(env, seed) -> expert``)."""
    from rnrdp_sim.ms3_experts import run_episode

    view = make_task_env(task)
    try:
        return [bool(run_episode(view.env, expert_factory(view.env, int(s)), int(s))[2]) for s in seeds]
    finally:
        view.close()
