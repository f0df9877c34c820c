"""``rnrdp-demos ms2-assets --out DIR``: write the stand-in chairs and faucets for ManiSkill2.

PushChair-v1 and TurnFaucet-v0 need PartNet-Mobility models; where those cannot be had,
the project's stand-in assets (:mod:`rnrdp_sim.ms2_assets`) take their place.  Point
``MS2_ASSET_DIR`` at ``DIR`` (the default, like mani_skill2's, is ``./data``).  Real
models already there are left as they are and are used in preference.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path(os.environ.get("MS2_ASSET_DIR", "data")),
                        help="asset folder (default $MS2_ASSET_DIR, else ./data)")


def run(args: argparse.Namespace) -> int:
    from rnrdp_sim.ms2_assets import STANDIN_LABEL, write_standins

    try:
        written = write_standins(args.out)
    except OSError as e:
        print(f"rnrdp-demos ms2-assets: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    for env_id, ids in written.items():
        print(f"{env_id}: {len(ids)} {STANDIN_LABEL} ({', '.join(ids)}) in {args.out}/partnet_mobility")
    print(f"use them with MS2_ASSET_DIR={args.out}")
    return 0
