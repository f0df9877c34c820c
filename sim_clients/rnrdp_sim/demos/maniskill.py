"""ManiSkill3 demonstrations from ManiSkill's own motion planner.

``rnrdp-demos maniskill --env StackCube --n 1000 --out data/stackcube`` does three
steps, each in ``.venv-demos/bin/python`` (numpy<2: ``mplib==0.1.1``, the planner,
segfaults under numpy 2, which the main venv has):

1. plan: ManiSkill's panda motion-planning solution for the task is run on seeds
   ``seed, seed+1, ...`` under ``pd_joint_pos``, recorded with ``RecordEpisode``
   (``obs_mode="none"``), keeping successful episodes only, until ``n`` succeed;
   with ``--procs P`` P planners take every P-th seed and their files are merged
   with ManiSkill's ``merge_trajectories``;
2. replay: ``python -m mani_skill.trajectory.replay_trajectory`` re-simulates
   them to ``obs_mode=state`` and the target control mode (converting the joint
   position actions), keeping the replays that still succeed;
3. report: successes/attempts, replays kept and demos per second.

Outputs in ``--out``: ``trajectory.h5/.json`` (the planner's pd_joint_pos actions)
and ``trajectory.state.<control_mode>.physx_cpu.h5/.json``, the file to train on
(``rnrdp.data.load_demos`` reads it).

This file is also the worker script: the main venv runs
``.venv-demos/bin/python sim_clients/rnrdp_sim/demos/maniskill.py worker ...``, so nothing at
module level imports more than the standard library.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import time
from pathlib import Path

# Tasks whose motion-planning solution ManiSkill 3.0.1 ships (module under
# mani_skill.examples.motionplanning.panda.solutions, each exposing solve(env, seed, debug, vis)).
SOLUTIONS = {
    "StackCube-v1": "stack_cube",
    "PickCube-v1": "pick_cube",
    "PushCube-v1": "push_cube",
}
PLANNER_CONTROL_MODE = "pd_joint_pos"
SIM_BACKEND = "physx_cpu"
RAW_NAME = "trajectory"
SETUP_HINT = "run scripts/setup-demos.sh (from the repository root) to create it"


def resolve_env_id(name: str) -> str:
    """``StackCube`` / ``stackcube`` / ``StackCube-v1`` -> ``StackCube-v1``."""
    for env_id in SOLUTIONS:
        base = env_id.rsplit("-", 1)[0]
        if name == env_id or name.lower() in (base.lower(), env_id.lower()):
            return env_id
    raise ValueError(f"no motion-planning solution for {name!r}; choose from {', '.join(SOLUTIONS)}")


def demos_python() -> Path | None:
    """The .venv-demos interpreter: $RNRDP_DEMOS_PYTHON, ./.venv-demos, or the repo's."""
    env = os.environ.get("RNRDP_DEMOS_PYTHON")
    if env:
        return Path(env) if Path(env).is_file() else None
    repo_root = Path(__file__).resolve().parents[3]
    for root in (Path.cwd(), repo_root):
        cand = root / ".venv-demos" / "bin" / "python"
        if cand.is_file():
            return cand
    return None


# --------------------------------------------------------------------------- CLI side


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="StackCube", help=f"task: {', '.join(SOLUTIONS)} (the -v1 may be left off)")
    parser.add_argument("--n", type=int, default=100, help="number of successful planned demos to collect")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--control-mode", default="pd_ee_delta_pos", help="control mode of the replayed demos")
    parser.add_argument("--procs", type=int, default=1, help="planner (and replay) processes")
    parser.add_argument(
        "--max-attempts", type=int, default=None,
        help="give up after this many planning attempts in all (default 2*n + 20)",
    )


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {proc.returncode}): {' '.join(map(str, cmd))}")


def _count_episodes(json_path: Path) -> int:
    with open(json_path) as f:
        return len(json.load(f)["episodes"])


def run(args: argparse.Namespace) -> int:
    try:
        env_id = resolve_env_id(args.env)
    except ValueError as exc:
        print(f"rnrdp-demos maniskill: {exc}", file=sys.stderr)
        return 2
    if args.n < 1 or args.procs < 1:
        print("rnrdp-demos maniskill: --n and --procs must be >= 1", file=sys.stderr)
        return 2
    py = demos_python()
    if py is None:
        print(
            "rnrdp-demos maniskill: .venv-demos/bin/python not found. The motion planner "
            "(mplib==0.1.1) needs its own venv with numpy<2; " + SETUP_HINT + ".",
            file=sys.stderr,
        )
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    max_attempts = args.max_attempts if args.max_attempts is not None else 2 * args.n + 20
    procs = min(args.procs, args.n)
    script = str(Path(__file__).resolve())
    t0 = time.perf_counter()

    # 1. plan: P workers, worker i takes seeds seed+i, seed+i+P, ...
    print(f"[demos] planning {args.n} {env_id} demos ({procs} process(es), {py})", file=sys.stderr)
    workers = []
    for i in range(procs):
        n_i = args.n // procs + (1 if i < args.n % procs else 0)
        name = RAW_NAME if procs == 1 else f"plan_part{i}"
        cmd = [
            str(py), script, "worker", "plan", "--env-id", env_id, "--n", str(n_i),
            "--seed", str(args.seed + i), "--seed-stride", str(procs),
            "--max-attempts", str(max(1, -(-max_attempts // procs))),
            "--out-dir", str(out), "--name", name, "--position", str(i),
        ]
        workers.append((name, subprocess.Popen(cmd)))
    failed = [name for name, p in workers if p.wait() != 0]
    if failed:
        print(f"rnrdp-demos maniskill: planner worker(s) {failed} failed", file=sys.stderr)
        return 1
    attempts = successes = 0
    for name, _ in workers:
        with open(out / f"{name}.summary.json") as f:
            s = json.load(f)
        attempts += s["attempts"]
        successes += s["successes"]
        os.remove(out / f"{name}.summary.json")
    if successes == 0:
        print(f"rnrdp-demos maniskill: no successful plan in {attempts} attempts", file=sys.stderr)
        return 1
    if procs > 1:
        parts = [str(out / f"{name}.h5") for name, _ in workers if (out / f"{name}.json").is_file()]
        _run([str(py), script, "worker", "merge", "--out", str(out / f"{RAW_NAME}.h5"), *parts], "merge")
        for part in parts:
            os.remove(part)
            os.remove(part[: -len(".h5")] + ".json")
    t_plan = time.perf_counter() - t0

    # 2. replay to state observations and the target controller, with ManiSkill's tool.
    raw = out / f"{RAW_NAME}.h5"
    for stale in glob.glob(str(out / f"{RAW_NAME}.state.*")):
        os.remove(stale)
    print(f"[demos] replaying to obs_mode=state, control_mode={args.control_mode}", file=sys.stderr)
    _run(
        [
            str(py), "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(raw),
            "--obs-mode", "state", "--target-control-mode", args.control_mode,
            "--sim-backend", SIM_BACKEND, "--save-traj", "--num-envs", str(procs),
        ],
        "replay_trajectory",
    )
    final = out / f"{RAW_NAME}.state.{args.control_mode}.{SIM_BACKEND}.h5"
    if not final.is_file():
        found = sorted(glob.glob(str(out / f"{RAW_NAME}.state.{args.control_mode}.*.h5")))
        if not found:
            print(f"rnrdp-demos maniskill: replay wrote no {final.name}", file=sys.stderr)
            return 1
        final = Path(found[0])
    kept = _count_episodes(final.with_suffix(".json"))
    total = time.perf_counter() - t0

    print(
        f"[demos] {env_id}: planned {successes}/{attempts} successful "
        f"({successes / attempts:.1%}) in {t_plan:.1f} s; replay kept {kept}/{successes}; "
        f"{kept} demos in {total:.1f} s = {kept / total:.2f} demos/s",
        file=sys.stderr,
    )
    print(str(final))
    if kept < args.n:
        print(f"[demos] warning: {kept} demos written, fewer than the {args.n} asked for", file=sys.stderr)
    return 0 if kept > 0 else 1


# ------------------------------------------------------------------ worker side (.venv-demos)


def _worker_plan(a: argparse.Namespace) -> int:
    import importlib

    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils.wrappers.record import RecordEpisode
    from tqdm import tqdm

    solve = importlib.import_module(
        f"mani_skill.examples.motionplanning.panda.solutions.{SOLUTIONS[a.env_id]}"
    ).solve
    env = gym.make(
        a.env_id, obs_mode="none", control_mode=PLANNER_CONTROL_MODE,
        render_mode="rgb_array", sim_backend=SIM_BACKEND,
    )
    env = RecordEpisode(
        env, output_dir=a.out_dir, trajectory_name=a.name, save_video=False,
        source_type="motionplanning",
        source_desc="ManiSkill's panda motion-planning solution, run by rnrdp-demos",
        record_reward=False, save_on_reset=False,
    )
    attempts = successes = planner_errors = 0
    seed = a.seed
    t0 = time.perf_counter()
    bar = tqdm(total=a.n, desc=f"plan {a.env_id} [{a.position}]", position=a.position, unit="demo",
               dynamic_ncols=True)
    while successes < a.n and attempts < a.max_attempts:
        attempts += 1
        try:
            res = solve(env, seed=seed, debug=False, vis=False)
        except Exception as exc:  # the planner raises on unreachable poses
            tqdm.write(f"seed {seed}: planner error: {exc}")
            res = -1
        failed_plan = isinstance(res, int) and res == -1
        ok = not failed_plan and bool(res[-1]["success"].item())
        planner_errors += failed_plan
        env.flush_trajectory(save=ok)
        if ok:
            successes += 1
            bar.update(1)
        bar.set_postfix(success=f"{successes}/{attempts}")
        seed += a.seed_stride
    bar.close()
    env.close()
    with open(Path(a.out_dir) / f"{a.name}.summary.json", "w") as f:
        json.dump(
            dict(attempts=attempts, successes=successes, planner_errors=planner_errors,
                 seconds=time.perf_counter() - t0), f,
        )
    if successes == 0:
        # RecordEpisode leaves an empty file; drop it so a later merge skips this part.
        for ext in (".h5", ".json"):
            p = Path(a.out_dir) / f"{a.name}{ext}"
            if p.exists():
                p.unlink()
    return 0


def _worker_merge(a: argparse.Namespace) -> int:
    from mani_skill.trajectory.merge_trajectory import merge_trajectories

    merge_trajectories(a.out, a.parts)
    return 0


def _worker_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="maniskill.py worker")
    sub = parser.add_subparsers(dest="step", required=True)
    p = sub.add_parser("plan")
    p.add_argument("--env-id", required=True, choices=sorted(SOLUTIONS))
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seed-stride", type=int, default=1)
    p.add_argument("--max-attempts", type=int, required=True)
    p.add_argument("--out-dir", required=True)
    p.add_argument("--name", default=RAW_NAME)
    p.add_argument("--position", type=int, default=0)
    m = sub.add_parser("merge")
    m.add_argument("--out", required=True)
    m.add_argument("parts", nargs="+")
    a = parser.parse_args(argv)
    return _worker_plan(a) if a.step == "plan" else _worker_merge(a)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "worker":
        sys.exit(_worker_main(sys.argv[2:]))
    sys.exit("usage: maniskill.py worker {plan,merge} ...  (use `rnrdp-demos maniskill` instead)")
