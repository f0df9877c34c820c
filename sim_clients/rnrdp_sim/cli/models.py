"""``rnrdp-client models --server URL [--json]``: the server's models as a table."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rnrdp_sim.cli.common import add_server_options, check_api_key, check_server_arg, fetch_models

HELP = "print the server's models as a table (JSON with --json)"

COLUMNS = ["model", "kind", "env id", "control mode", "obs/act", "NFE/action", "sampler", "replicas"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_server_options(p)
    p.add_argument("--json", action="store_true", help="print the models as JSON")


def _cell(v: Any) -> str:
    return "-" if v is None or v == "" else f"{v:g}" if isinstance(v, float) else str(v)


def table(models: list[dict]) -> str:
    """One row per /models entry; a missing field is ``-``."""
    from rnrdp_sim.report import format_table

    rows = [[_cell(m.get("name")), _cell(m.get("kind")), _cell(m.get("env_id")), _cell(m.get("control_mode")),
             f"{_cell(m.get('obs_dim'))}/{_cell(m.get('action_dim'))}", _cell(m.get("nfe_per_action")),
             _cell(m.get("sampler")), _cell(",".join(m.get("replicas") or []))] for m in models]
    return format_table(COLUMNS, rows)


def run(args) -> int:
    rc = check_api_key(args)
    if rc:
        return rc
    rc = check_server_arg(args)
    if rc:
        return rc
    models = fetch_models(args)
    if isinstance(models, int):
        return models
    if args.json:
        print(json.dumps([dict(m) for m in models], indent=1, default=str))
    else:
        print(table(models))
    return 0
