"""``rnrdp-client``: simulator episodes against a running ``rnrdp-serve``, and the tools
around them.

    rnrdp-client run --env Relocate --server http://127.0.0.1:8000 --episodes 100 --seed 0
    rnrdp-client run --env StackCube --server zenoh --realtime --rate 5 10 20 --out runs/sc
    rnrdp-client run --env Door --obs rgb --server http://127.0.0.1:8000     # camera frames (visual model)
    rnrdp-client compare runs/a/report.json runs/b [--png cmp.png]
    rnrdp-client models --server http://127.0.0.1:8000 [--json]
    rnrdp-client eval --ckpt checkpoints/relocate-dp:ddim8 --episodes 50      # in process, no server

Each subcommand lives in its own module with ``add_arguments(parser)``, an optional
``check(parser, args)`` for the rules between options, and ``run(args) -> int``.  A line
whose first word is not a subcommand is the flat form from before the subcommands
(``rnrdp-client --env Relocate ...``, ``--compare``, ``--list-models``, ``--ckpt``), routed
to the matching subcommand by :mod:`rnrdp_sim.cli.legacy`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from rnrdp_sim.cli.common import (
    EXIT_MISMATCH, EXIT_SERVER, EXIT_UNAVAILABLE, EXIT_USAGE, CliParser, add_debug, check_api_key, err, set_debug,
)
from rnrdp_sim.cli.run import redact_argv, wire_line

# (the exit codes, redact_argv and wire_line were imported from the one-file rnrdp_sim.cli)
__all__ = ["main", "build_parser", "SUBCOMMANDS", "EXIT_USAGE", "EXIT_UNAVAILABLE", "EXIT_MISMATCH", "EXIT_SERVER",
           "redact_argv", "wire_line"]

# subcommand -> module
SUBCOMMANDS = {
    "run": "rnrdp_sim.cli.run",
    "compare": "rnrdp_sim.cli.compare",
    "models": "rnrdp_sim.cli.models",
    "eval": "rnrdp_sim.cli.eval",
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The top-level parser and each subcommand's."""
    parser = CliParser(prog="rnrdp-client", description=__doc__.split("\n\n")[0].replace("``", ""),
                       epilog="The flat form from before the subcommands (rnrdp-client --env ... / --compare / "
                              "--list-models / --ckpt) still works.")
    sub = parser.add_subparsers(dest="command", metavar="{" + ",".join(SUBCOMMANDS) + "}")
    subs = {}
    for name, module in SUBCOMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        add_debug(p)
        subs[name] = p
    return parser, subs


def _parse(argv: list[str]) -> tuple[str, argparse.Namespace]:
    """``(subcommand, args)``; a usage error raises SystemExit after its one line."""
    first = argv[0] if argv else None
    if first in SUBCOMMANDS or first in ("-h", "--help"):
        parser, subs = build_parser()
        args = parser.parse_args(argv)
        name = args.command
        p = subs[name]
    elif first is None:
        err(f"choose a subcommand: {', '.join(SUBCOMMANDS)} (see rnrdp-client --help)")
        raise SystemExit(EXIT_USAGE)
    else:
        from rnrdp_sim.cli import legacy

        p = legacy.build_parser()
        args = p.parse_args(argv)
        rc = check_api_key(args)  # the flat form checked the key before anything else, whatever the mode
        if rc:
            raise SystemExit(rc)
        name = legacy.route(p, args)
    set_debug(args.debug)
    check = getattr(importlib.import_module(SUBCOMMANDS[name]), "check", None)
    if check is not None:
        check(p, args)
    return name, args


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    set_debug(False)  # until this line's --debug is parsed (main may run more than once in a process)
    try:
        try:
            name, args = _parse(argv)
        except SystemExit as e:  # usage errors and --help: return the code (tests call main() directly)
            return 0 if e.code is None else e.code if isinstance(e.code, int) else EXIT_USAGE
        args.argv = argv  # for the report (with the API key redacted)
        return int(importlib.import_module(SUBCOMMANDS[name]).run(args) or 0)
    except KeyboardInterrupt:
        err("interrupted")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
