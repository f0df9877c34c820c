"""``rnrdp-demos``: make demonstration files for training.

    rnrdp-demos maniskill --env StackCube --n 1000 --out data/stackcube
    rnrdp-demos maniskill-visual --traj data/stackcube/trajectory.state....h5 --obs rgb --size 84
    rnrdp-demos adroit ...   [--obs rgb|rgbd --camera vil_camera --size 84]
    rnrdp-demos ms2 --env StackCube-v0 --n 300 --out data/stackcube-v0   (.venv-ms2)
    rnrdp-demos ms2-assets --out data
    rnrdp-demos ms3 --env RollBall --n 500 --out data/rollball
    rnrdp-demos check --env Relocate --data DIR [--minutes 3] [--seeds 7000:7020]
    rnrdp-demos export-lerobot --data H5_OR_DIR --out DIR   (a LeRobot v3.0 dataset)

Each subcommand lives in its own module with ``add_arguments(parser)`` and
``run(args) -> int``; the adroit one is imported only when asked for.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "maniskill": ("rnrdp_sim.demos.maniskill", "ManiSkill3 demos from ManiSkill's motion planner"),
    "maniskill-visual": ("rnrdp_sim.demos.maniskill_visual",
                         "ManiSkill3 demos replayed to rgb / rgbd camera observations (replay_trajectory)"),
    "adroit": ("rnrdp_sim.demos.adroit", "Adroit hand demos"),
    "ms2": ("rnrdp_sim.demos.ms2", "ManiSkill2 demos from the project's scripted experts (run with .venv-ms2)"),
    "ms2-assets": ("rnrdp_sim.demos.ms2_assets",
                   "stand-in chairs and faucets for ManiSkill2's PushChair / TurnFaucet (no PartNet-Mobility)"),
    "ms3": ("rnrdp_sim.demos.ms3", "ManiSkill3 demos from the project's scripted experts (RollBall)"),
    "check": ("rnrdp_sim.demos.learnability",
              "learnability check: an MLP regressor trained on Adroit or ManiSkill3 RollBall demos, closed loop on held-out seeds"),
    "export-lerobot": ("rnrdp_sim.demos.lerobot_export", "write demos (any format rnrdp-train reads) as a LeRobot v3.0 dataset"),
}


def _load(name: str):
    module, _ = SUBCOMMANDS[name]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None
        raise


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, object | None]:
    parser = argparse.ArgumentParser(prog="rnrdp-demos", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", metavar="{" + ",".join(SUBCOMMANDS) + "}")
    # The subcommand is the first argument that is not an option (the top level has only -h).
    chosen = next((a for a in argv if not a.startswith("-")), None)
    module = None
    for name, (_, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        # Only the chosen subcommand's module is imported, so a missing or heavy
        # module for another subcommand costs nothing.
        if name == chosen:
            module = _load(name)
            if module is not None:
                module.add_arguments(p)
    return parser, module


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, module = build_parser(argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen in SUBCOMMANDS and module is None:
        print(
            f"rnrdp-demos {chosen}: module {SUBCOMMANDS[chosen][0]} is not available "
            f"(sim_clients/rnrdp_sim/demos/{chosen}.py is missing from this install)",
            file=sys.stderr,
        )
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
