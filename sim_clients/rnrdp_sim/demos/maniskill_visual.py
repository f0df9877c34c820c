"""ManiSkill3 state demos replayed to camera observations (``rnrdp-demos maniskill-visual``).

    rnrdp-demos maniskill-visual --traj data/stackcube/trajectory.state.pd_ee_delta_pos.physx_cpu.h5 \\
        --obs rgb --size 84 [--out DIR] [--count N]

ManiSkill's own ``mani_skill.trajectory.replay_trajectory`` does the work, replaying the
recorded env states (``--use-env-states``: every frame shows exactly the recorded scene)
with ``obs_mode`` rgb or rgbd.  The tool takes the env's kwargs from the trajectory's json,
so the camera size goes in there: ``--out`` gets a link to the ``.h5`` and a copy of its
json with ``sensor_configs`` ``{width, height}``, and the tool writes
``<out>/<name>.<obs>.<control_mode>.physx_cpu.h5/.json`` beside them, which
``rnrdp.data.load_demos`` reads (``obs/sensor_data/<cam>/rgb|depth`` as lazy frames).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

OBS_MODES = ("rgb", "rgbd")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--traj", required=True, type=Path, help="ManiSkill3 trajectory .h5 (its .json beside it)")
    parser.add_argument("--obs", choices=OBS_MODES, default="rgb", help="camera observation mode (default rgb)")
    parser.add_argument("--size", type=int, default=84, help="camera image side in pixels (default 84)")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: <traj dir>/<obs>-<size>)")
    parser.add_argument("--count", type=int, default=None, help="replay only the first COUNT episodes")
    parser.add_argument("--allow-failure", action="store_true",
                        help="keep episodes that do not end in success (default: only successful ones)")


def prepare(traj: Path, out: Path, size: int) -> Path:
    """Link ``traj`` into ``out`` with a json asking for ``size`` x ``size`` cameras; the link."""
    src_json = traj.with_suffix(".json")
    if not traj.is_file() or not src_json.is_file():
        raise ValueError(f"{traj}: needs the .h5 and its .json beside it")
    meta = json.loads(src_json.read_text())
    kwargs = meta.get("env_info", {}).get("env_kwargs")
    if not isinstance(kwargs, dict):
        raise ValueError(f"{src_json}: key 'env_info.env_kwargs' is missing or not an object")
    kwargs["sensor_configs"] = {"width": int(size), "height": int(size)}
    out.mkdir(parents=True, exist_ok=True)
    # The tool names its output after the part of the file name before the first dot.
    link = out / (traj.name.split(".")[0] + ".h5")
    if link.resolve() == traj.resolve() and not link.is_symlink():
        raise ValueError(f"--out {out} is the trajectory's own folder; pick another")
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(traj.resolve())
    link.with_suffix(".json").write_text(json.dumps(meta))
    return link


def _recorded_backend(json_path: Path) -> str | None:
    """The physics backend the trajectory was recorded on, in replay_trajectory's names."""
    backend = json.loads(json_path.read_text())["env_info"]["env_kwargs"].get("sim_backend")
    return {"cpu": "physx_cpu", "gpu": "physx_gpu"}.get(backend, backend) if isinstance(backend, str) else None


def run(args: argparse.Namespace) -> int:
    if not 8 <= args.size <= 1024:
        print(f"rnrdp-demos maniskill-visual: --size must be in [8, 1024], got {args.size}", file=sys.stderr)
        return 2
    traj = args.traj.resolve()
    out = (args.out or traj.parent / f"{args.obs}-{args.size}").resolve()
    try:
        link = prepare(traj, out, args.size)
    except (ValueError, OSError, json.JSONDecodeError) as exc:
        print(f"rnrdp-demos maniskill-visual: {exc}", file=sys.stderr)
        return 2
    cmd = [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(link),
           "--obs-mode", args.obs, "--use-env-states", "--save-traj"]
    backend = _recorded_backend(link.with_suffix(".json"))
    if backend:  # replay on the recorded backend (the tool warns, and guesses, otherwise)
        cmd += ["--sim-backend", backend]
    if args.count is not None:
        cmd += ["--count", str(args.count)]
    if args.allow_failure:
        cmd.append("--allow-failure")
    try:
        proc = subprocess.run(cmd)
    finally:
        link.unlink()
        link.with_suffix(".json").unlink()
    written = sorted(out.glob(f"{link.stem}.{args.obs}.*.h5"))
    if proc.returncode != 0 or not written:
        print(f"rnrdp-demos maniskill-visual: replay_trajectory failed (exit {proc.returncode}): {' '.join(cmd)}",
              file=sys.stderr)
        return 1
    with open(written[0].with_suffix(".json")) as f:
        kept = len(json.load(f)["episodes"])
    print(f"[demos] {kept} episodes replayed to obs_mode={args.obs} {args.size}x{args.size}", file=sys.stderr)
    print(str(written[0]))
    return 0 if kept else 1
