"""What the ``rnrdp-client`` subcommands share: exit codes, one-line errors, argparse
validators, the server options and the server's error messages."""

from __future__ import annotations

import argparse
import re
import sys
from typing import Any, Callable, NoReturn

EXIT_USAGE = 2
EXIT_UNAVAILABLE = 3  # simulator / assets / Vulkan / client library missing
EXIT_MISMATCH = 4  # the served model does not fit the env
EXIT_SERVER = 5  # server unreachable or failed mid-run

_debug = False  # --debug: err() also prints the traceback of the exception being handled


def set_debug(on: bool) -> None:
    global _debug
    _debug = bool(on)


def err(msg: str) -> None:
    """``rnrdp-client: MSG`` on stderr (after the traceback being handled, with --debug)."""
    if _debug and sys.exc_info()[0] is not None:
        import traceback

        traceback.print_exc(file=sys.stderr)
    print(f"rnrdp-client: {msg}", file=sys.stderr, flush=True)


class CliParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``rnrdp-client: MSG``, with exit 2."""

    def error(self, message: str) -> NoReturn:
        # A validator names its option itself ("--episodes must be >= 1"); argparse's
        # "argument --episodes: " in front would say it twice.
        message = re.sub(r"^argument [^:]+: (?=--)", "", message)
        # (no traceback even with --debug: the line says all there is)
        print(f"rnrdp-client: {message}; see {self.prog} --help", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_USAGE)


def number(kind: type, option: str, *, ge: float | None = None, gt: float | None = None,
           le: float | None = None, unit: str = "", show: bool = False) -> Callable[[str], Any]:
    """An argparse ``type=``: ``kind(text)`` checked against the bounds, or an error that
    names ``option`` ("--episodes must be >= 1"; with ``show``, the value too: "... (got -5)")."""

    def parse(text: str):
        v = kind(text)  # a ValueError: argparse's "invalid int value: 'x'"
        got = f" (got {text})" if show else ""
        # `not v >= lo` (rather than `v < lo`) also refuses nan
        if ge is not None and le is not None and not ge <= v <= le:
            raise argparse.ArgumentTypeError(f"{option} must be in [{ge:g}, {le:g}]{unit}{got}")
        if ge is not None and le is None and not v >= ge:
            raise argparse.ArgumentTypeError(f"{option} must be >= {ge:g}{got}")
        if gt is not None and not v > gt:
            raise argparse.ArgumentTypeError(f"{option} must be > {gt:g}{got}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in "invalid int value"
    return parse


def add_env(p: argparse.ArgumentParser, *, required: bool, help_extra: str = "") -> None:
    p.add_argument("--env", required=required,
                   help="task short name (Relocate, Door, Pen, Hammer, PushT, RollBall, StackCube, StackCube-v0, "
                        "TurnFaucet, PushChair) or a full env id" + help_extra)


def add_server_options(p: argparse.ArgumentParser) -> None:
    """--server and how to reach it: Zenoh settings, API key, outage retries."""
    p.add_argument("--server", default="http://127.0.0.1:8000",
                   help="http://HOST:PORT, or zenoh / zenoh:ENDPOINT (e.g. zenoh:tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                   help="Zenoh: peer (default) or client of the router named by --server zenoh:ENDPOINT")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 settings to start from, e.g. deploy/zenoh-tls/robot.json5 for a TLS router")
    p.add_argument("--retry-s", type=number(float, "--retry-s", ge=0), default=30.0, metavar="S",
                   help="ride out a server outage: retry an unreachable server with backoff for up to S seconds, then "
                        "re-create and re-ladder the lost session and go on; the report counts the outages "
                        "(default 30; 0: fail at once)")
    p.add_argument("--api-key", default=None, metavar="KEY",
                   help="API key for a server run with --api-keys (default: $RNRDP_API_KEY, which keeps it out of "
                        "the process list); never written to the report")


def add_episode_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=number(int, "--episodes", ge=1), default=100)
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i for the env and its policy session")
    p.add_argument("--max-steps", type=number(int, "--max-steps", ge=1), default=None,
                   help="override the episode length (quick runs)")


def add_obs_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--obs", choices=("state", "rgb", "rgbd"), default="state",
                   help="what the env sends: state (default), or camera frames (rgb; rgbd adds depth) plus the robot's "
                        "own state, for a visual model; the model's /models obs_spec must match exactly")
    p.add_argument("--camera", default=None,
                   help="camera(s) for --obs rgb|rgbd, comma-separated (default: the model's; Adroit vil_camera, "
                        "ManiSkill3 base_camera)")
    p.add_argument("--size", type=number(int, "--size", ge=8, le=1024, unit=" pixels"), default=None,
                   help="image side in pixels for --obs rgb|rgbd (default: the model's)")


def add_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_debug(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", help="on an error, also show the traceback")


def check_api_key(args) -> int:
    """0, or EXIT_USAGE after saying why --api-key (else $RNRDP_API_KEY) is unusable."""
    try:
        from rnrdp_client.client import resolve_api_key

        resolve_api_key(args.api_key)
    except ImportError:
        pass  # the commands that need the client library say so themselves
    except ValueError as e:
        err(f"--api-key / RNRDP_API_KEY: {e}")
        return EXIT_USAGE
    return 0


def server_error_message(server: str, e: BaseException) -> str:
    s = f"{type(e).__name__}: {e}".strip()
    if getattr(e, "code", None) == "unauthorized":
        return (f"the policy server at {server} refused this client's API key ({getattr(e, 'message', e)}); "
                "pass --api-key KEY or set RNRDP_API_KEY")
    if server.lower().startswith("http"):
        hint = f"\nIs rnrdp-serve running with --http {re.sub(r'^https?://', '', server).rstrip('/')}?"
    else:
        hint = "\nIs rnrdp-serve running with --zenoh (and a --zenoh-listen endpoint this client can reach)?"
    return f"cannot use the policy server at {server}: {s}{hint}"


def is_server_error(e: BaseException) -> bool:
    mod = type(e).__module__ or ""
    return (
        isinstance(e, (ConnectionError, TimeoutError, OSError))
        or mod.startswith(("rnrdp_client", "httpx", "httpcore", "zenoh"))
    )


def check_server_arg(args) -> int:
    """0 when the client library imports and ``--server`` is well formed; else an exit code
    after a one-line error (the library is optional: a simulator machine may lack it)."""
    try:
        from rnrdp_client.client import check_server
    except ImportError as e:
        err(f"the client library rnrdp_client is missing ({e}); install it with pip install -e '.[client]'")
        return EXIT_UNAVAILABLE
    try:
        check_server(args.server)
    except ValueError as e:
        err(f"--server: {e}")
        return EXIT_USAGE
    return 0


def zenoh_kw(args) -> dict[str, Any]:
    """``{"zenoh": ZenohOptions(...)}`` from --zenoh-mode and --zenoh-config for PolicyClient /
    list_models, or ``{}`` when neither is given (the client's defaults)."""
    given = {k: v for k, v in (("mode", args.zenoh_mode), ("config_file", args.zenoh_config)) if v is not None}
    if not given:
        return {}
    from rnrdp_client import ZenohOptions

    return {"zenoh": ZenohOptions(**given)}


def list_models_retrying(server: str, retry_s: float, **kw: Any) -> list[dict]:
    """``list_models`` (``kw``: its keywords), an unreachable server retried for up to
    ``retry_s`` (it may be starting)."""
    from rnrdp_client import list_models
    from rnrdp_client.waiting import until_up

    return until_up(retry_s, "list_models", lambda: list_models(server, **kw))


def fetch_models(args) -> list[dict] | int:
    """The server's /models entries, or an exit code after a one-line error (unreachable or
    refusing server)."""
    try:
        return list_models_retrying(args.server, args.retry_s, api_key=args.api_key, **zenoh_kw(args))
    except Exception as e:  # noqa: BLE001
        if not is_server_error(e):
            raise
        err(server_error_message(args.server, e))
        return EXIT_SERVER
