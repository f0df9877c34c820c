"""The flat command lines from before the subcommands, which scripts and notes still use:

    rnrdp-client --env Relocate --server URL ...      -> run
    rnrdp-client --compare A B [--png PATH]           -> compare
    rnrdp-client --list-models --server URL [--json]  -> models
    rnrdp-client --ckpt PATH[:SAMPLER] ...            -> eval

One parser takes every option, as the old one did (an option a mode does not use is
ignored), and :func:`route` names the subcommand the line means.
"""

from __future__ import annotations

import argparse

from rnrdp_sim.cli import compare as compare_cmd
from rnrdp_sim.cli import eval as eval_cmd
from rnrdp_sim.cli import run as run_cmd
from rnrdp_sim.cli.common import (
    CliParser, add_debug, add_env, add_episode_options, add_obs_options, add_progress, add_server_options,
)


def build_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="rnrdp-client", description="The flat form of rnrdp-client (see rnrdp-client --help).")
    add_env(p, required=False)
    add_server_options(p)
    run_cmd.add_own_options(p)
    add_episode_options(p)
    add_obs_options(p)
    add_progress(p)
    p.add_argument("--list-models", action="store_true",
                   help="print the server's models as a table (JSON with --json) and exit")
    eval_cmd.add_own_options(p, required=False)
    p.add_argument("--compare", nargs="+", metavar="REPORT", help="print reports (or run folders) side by side")
    compare_cmd.add_png(p)
    add_debug(p)
    return p


def route(p: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The subcommand the flat line ``args`` means, with ``args`` completed for it; the old
    line's conflicts are usage errors (``p.error``)."""
    if args.png and not args.compare:
        p.error("--png goes with --compare")
    if args.compare:
        args.reports = args.compare
        return "compare"
    if args.list_models:
        if args.json not in (None, "-"):
            p.error("--list-models --json prints to stdout; it takes no PATH")
        args.json = args.json is not None
        return "models"
    if args.ckpt:
        return "eval"
    if args.init or args.json is not None:
        p.error("--init goes with --ckpt, --json with --ckpt or --list-models")
    if not args.env:
        p.error("--env is required (or --compare / --list-models / --ckpt)")
    return "run"
