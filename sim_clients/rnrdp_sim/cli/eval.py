"""``rnrdp-client eval --ckpt PATH[:SAMPLER]``: score a checkpoint in this process, no server.

All episodes run in lock-step and batched (quick scoring; no latency is measured).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rnrdp_sim.cli.common import (
    EXIT_UNAVAILABLE, EXIT_USAGE, add_env, add_episode_options, add_obs_options, add_progress, err,
)

HELP = "run a checkpoint in this process, all episodes batched (no server, no latency measured)"


def add_own_options(p: argparse.ArgumentParser, *, required: bool = True) -> None:
    """The options only eval has (the flat legacy form takes them too, none required)."""
    p.add_argument("--ckpt", required=required, default=None, metavar="PATH[:SAMPLER]",
                   help="the checkpoint; DP takes a sampler: PATH:ddpm, PATH:ddim8")
    p.add_argument("--init", choices=("ladder", "ladder-matched", "noise"), default=None,
                   help="RNR-DP: laddering with the release's labels (default), with labels matching the "
                        "slots' levels, or a pure-noise start")
    p.add_argument("--action-horizon", type=int, default=None, metavar="T_A",
                   help="DP, CP, DP-EDM: actions executed per plan, as rnrdp-serve --dp-action-horizon "
                        "(default: the checkpoint's)")
    p.add_argument("--runtime", choices=("torch", "openvino", "onnxruntime"), default="torch",
                   help="what runs the forward, as rnrdp-serve --runtime (default: torch)")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="PATH",
                   help="also write the result to PATH (no PATH: print it as JSON instead of the line)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_own_options(p)
    add_env(p, required=False, help_extra=" (default: the checkpoint's)")
    add_episode_options(p)
    add_obs_options(p)
    add_progress(p)


def run(args) -> int:
    from rnrdp_sim.envs import EnvUnavailable
    from rnrdp_sim.inprocess import evaluate_checkpoint, parse_ckpt_arg

    path, sampler = parse_ckpt_arg(args.ckpt)
    try:
        from rnrdp.checkpoint import CheckpointError
    except ImportError as e:
        err(f"--ckpt runs the policy here and needs torch and rnrdp ({e}); install '.[core]'")
        return EXIT_UNAVAILABLE
    try:
        r = evaluate_checkpoint(path, args.env, episodes=args.episodes, seed=args.seed, sampler=sampler,
                                init=args.init, max_steps=args.max_steps, progress=not args.no_progress,
                                obs=None if args.obs == "state" else args.obs, camera=args.camera, size=args.size,
                                runtime=getattr(args, "runtime", "torch"),
                                action_horizon=getattr(args, "action_horizon", None))
    except (CheckpointError, ValueError, OSError) as e:
        err(str(e).splitlines()[0] if str(e) else type(e).__name__)
        return EXIT_USAGE
    except EnvUnavailable as e:
        err(str(e))
        return EXIT_UNAVAILABLE
    if args.json == "-":  # the result as JSON on stdout, in place of the line
        print(json.dumps(r.to_dict(), indent=1))
        return 0
    print(r.line())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r.to_dict(), indent=1))
    return 0
