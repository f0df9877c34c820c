"""``rnrdp-client``: run simulator episodes against a running ``rnrdp-serve``.

    rnrdp-client --env Relocate --server http://127.0.0.1:8000 --episodes 100 --seed 0
    rnrdp-client --env StackCube --server zenoh --realtime --rate 5 10 20 --out runs/sc
    rnrdp-client --compare runs/a/report.json runs/b/report.json
    rnrdp-client --ckpt checkpoints/relocate-dp.pt:ddim8 --episodes 50   # in process, no server
    rnrdp-client --env Door --obs rgb --server http://127.0.0.1:8000        # camera frames (visual model)
"""

from __future__ import annotations

import argparse
import re
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

EXIT_USAGE = 2
EXIT_UNAVAILABLE = 3  # simulator / assets / Vulkan / client library missing
EXIT_MISMATCH = 4  # the served model does not fit the env
EXIT_SERVER = 5  # server unreachable or failed mid-run


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rnrdp-client",
        description="Run simulator episodes against a running rnrdp-serve, one action per observation, "
        "and report success, latency and deadline misses.",
    )
    p.add_argument("--env", help="task short name (Relocate, Door, Pen, Hammer, PushT, RollBall, StackCube, "
                   "StackCube-v0, TurnFaucet, PushChair) or a full env id")
    p.add_argument("--server", default="http://127.0.0.1:8000",
                   help="http://HOST:PORT, or zenoh / zenoh:ENDPOINT (e.g. zenoh:tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                   help="Zenoh: peer (default) or client of the router named by --server zenoh:ENDPOINT")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 settings to start from, e.g. deploy/zenoh-tls/robot.json5 for a TLS router")
    p.add_argument("--model", default=None, help="served model name (default: the one that fits the env)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i for the env and its policy session")
    p.add_argument("--sessions", type=int, default=1, help="episodes run concurrently, one server session each")
    p.add_argument("--realtime", action="store_true",
                   help="step the env on the wall clock; a late action means the previous one is held")
    p.add_argument("--rate", type=float, nargs="+", metavar="HZ",
                   help="control rate(s) for --realtime (default: the env's, Adroit 100, ManiSkill 20)")
    p.add_argument("--max-steps", type=int, default=None, help="override the episode length (quick runs)")
    p.add_argument("--control-mode", default=None, help="override the env's control mode (ManiSkill)")
    p.add_argument("--obs", choices=("state", "rgb", "rgbd"), default="state",
                   help="what the env sends: state (default), or camera frames (rgb; rgbd adds depth) plus the robot's "
                        "own state, for a visual model; the model's /models obs_spec must match exactly")
    p.add_argument("--camera", default=None,
                   help="camera(s) for --obs rgb|rgbd, comma-separated (default: the model's; Adroit vil_camera, "
                        "ManiSkill3 base_camera)")
    p.add_argument("--size", type=int, default=None, help="image side in pixels for --obs rgb|rgbd (default: the model's)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for one reply")
    p.add_argument("--retry-s", type=float, default=30.0, metavar="S",
                   help="ride out a server outage: retry an unreachable server with backoff for up to S seconds, then "
                        "re-create and re-ladder the lost session and go on; the report counts the outages (default 30; 0: fail at once)")
    p.add_argument("--api-key", default=None, metavar="KEY",
                   help="API key for a server run with --api-keys (default: $RNRDP_API_KEY, which keeps it out of "
                        "the process list); never written to the report")
    p.add_argument("--wait", choices=("auto", "spin", "block"), default="auto",
                   help="how the client waits for a reply: auto (default: poll up to 50 ms while a core is spare, then sleep), "
                        "spin (always poll: one busy core per waiting session) or block (always sleep)")
    p.add_argument("--out", default=None, help="output folder (default runs/client/ENV-MODEL-TRANSPORT-MODE-TIME)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--list-models", action="store_true", help="print the server's models as a table (JSON with --json) and exit")
    p.add_argument("--ckpt", default=None, metavar="PATH[:SAMPLER]",
                   help="no server: run the checkpoint in this process, all episodes in lock-step and batched "
                        "(quick scoring; no latency is measured). DP takes a sampler: PATH:ddpm, PATH:ddim8")
    p.add_argument("--init", choices=("ladder", "noise"), default=None,
                   help="with --ckpt, RNR-DP: laddering (default) or pure-noise start")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="PATH",
                   help="with --ckpt: also write the result to PATH (no PATH: print it as JSON instead of the line); "
                        "with --list-models: print the models as JSON")
    p.add_argument("--compare", nargs="+", metavar="REPORT", help="print reports (or run folders) side by side")
    p.add_argument("--png", default=None, metavar="PATH",
                   help="with --compare: also plot to PATH, one row per task: success (%%, 95%% CI, episodes per bar), "
                        "deadline misses (%%) and latency p50/p99 against the deadline")
    p.add_argument("--debug", action="store_true", help="on an error, also show the traceback")
    return p


_DEBUG = False  # --debug: _err also prints the traceback of the exception being handled


def _err(msg: str) -> None:
    if _DEBUG and sys.exc_info()[0] is not None:
        import traceback

        traceback.print_exc(file=sys.stderr)
    print(f"rnrdp-client: {msg}", file=sys.stderr, flush=True)


def _server_error_message(server: str, e: BaseException) -> str:
    s = f"{type(e).__name__}: {e}".strip()
    if getattr(e, "code", None) == "unauthorized":
        return (f"the policy server at {server} refused this client's API key ({getattr(e, 'message', e)}); "
                "pass --api-key KEY or set RNRDP_API_KEY")
    hint = ""
    if server.lower().startswith("http"):
        hint = f"\nIs rnrdp-serve running with --http {re.sub(r'^https?://', '', server).rstrip('/')}?"
    else:
        hint = "\nIs rnrdp-serve running with --zenoh (and a --zenoh-listen endpoint this client can reach)?"
    return f"cannot use the policy server at {server}: {s}{hint}"


def _is_server_error(e: BaseException) -> bool:
    mod = type(e).__module__ or ""
    return (
        isinstance(e, (ConnectionError, TimeoutError, OSError))
        or mod.startswith(("rnrdp_client", "httpx", "httpcore", "zenoh"))
    )


def _zenoh_kw(args) -> dict[str, Any]:
    """The PolicyClient / list_models keywords of --zenoh-mode and --zenoh-config (only those given)."""
    kw = {"zenoh_mode": args.zenoh_mode, "zenoh_config": args.zenoh_config}
    return {k: v for k, v in kw.items() if v is not None}


def _list_models(server: str, retry_s: float, **kw: Any) -> list[dict]:
    """``list_models`` (``kw``: its keywords), an unreachable server retried for up to
    ``retry_s`` (it may be starting)."""
    from rnrdp_client import ServerUnavailable, list_models
    from rnrdp_client.resilience import Attempts

    tries = Attempts(retry_s, "list_models")
    while True:
        tries.begin()
        try:
            return list_models(server, **kw)
        except ServerUnavailable as e:
            tries.failed(e)


def redact_argv(argv: list[str], secret: str | None) -> list[str]:
    """``argv`` with the API key ``secret`` (however the option was spelled) replaced, for the report."""
    if not secret:
        return argv
    return [a.replace(secret, "***") for a in argv]


def _slug(s: Any) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", str(s)).strip("-") or "x"


def _progress(total: int, desc: str, disable: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a declared dependency
        return None
    return tqdm(total=total, desc=desc, unit="ep", disable=disable, file=sys.stderr, dynamic_ncols=True)


def _run_inprocess(args) -> int:
    import json

    from rnrdp_sim.envs import EnvUnavailable
    from rnrdp_sim.inprocess import evaluate_checkpoint, parse_ckpt_arg

    path, sampler = parse_ckpt_arg(args.ckpt)
    if args.episodes < 1:
        _err("--episodes must be >= 1")
        return EXIT_USAGE
    try:
        from rnrdp.checkpoint import CheckpointError
    except ImportError as e:
        _err(f"--ckpt runs the policy here and needs torch and rnrdp ({e}); install '.[core]'")
        return EXIT_UNAVAILABLE
    try:
        r = evaluate_checkpoint(path, args.env, episodes=args.episodes, seed=args.seed, sampler=sampler,
                                init=args.init, max_steps=args.max_steps, progress=not args.no_progress,
                                obs=None if args.obs == "state" else args.obs, camera=args.camera, size=args.size)
    except (CheckpointError, ValueError, OSError) as e:
        _err(str(e).splitlines()[0] if str(e) else type(e).__name__)
        return EXIT_USAGE
    except EnvUnavailable as e:
        _err(str(e))
        return EXIT_UNAVAILABLE
    if args.json == "-":  # the result as JSON on stdout, in place of the line
        print(json.dumps(r.to_dict(), indent=1))
        return 0
    print(r.line())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r.to_dict(), indent=1))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:
        _err("interrupted")
        return 130


def _main(argv: Sequence[str] | None) -> int:
    global _DEBUG
    args = _parser().parse_args(argv)
    _DEBUG = args.debug
    try:
        from rnrdp_client.client import resolve_api_key

        resolve_api_key(args.api_key)  # --api-key, else $RNRDP_API_KEY: a bad one is a usage error
    except ImportError:
        pass  # the commands that need the client library say so themselves
    except ValueError as e:
        _err(f"--api-key / RNRDP_API_KEY: {e}")
        return EXIT_USAGE

    if args.png and not args.compare:
        _err("--png goes with --compare")
        return EXIT_USAGE
    if args.compare:
        from rnrdp_sim.report import compare

        try:
            print(compare(args.compare, png=args.png))
            if args.png:
                print(f"plot: {args.png}")
        except (OSError, ValueError, KeyError) as e:
            _err(f"cannot compare: {e}")
            return EXIT_USAGE
        return 0

    if args.list_models:
        try:
            from rnrdp_client.client import check_server
        except ImportError as e:
            _err(f"the client library is missing ({e}); install it with pip install -e '.[client]'")
            return EXIT_UNAVAILABLE
        try:
            check_server(args.server)
        except ValueError as e:
            _err(f"--server: {e}")
            return EXIT_USAGE
        try:
            models = _list_models(args.server, args.retry_s, api_key=args.api_key, **_zenoh_kw(args))
        except Exception as e:  # noqa: BLE001
            if not _is_server_error(e):
                raise
            _err(_server_error_message(args.server, e))
            return EXIT_SERVER
        if args.json is not None:
            if args.json != "-":
                _err("--list-models --json prints to stdout; it takes no PATH")
                return EXIT_USAGE
            import json

            print(json.dumps([dict(m) for m in models], indent=1, default=str))
            return 0
        from rnrdp_sim.report import format_table

        def cell(v: Any) -> str:
            return "-" if v is None or v == "" else f"{v:g}" if isinstance(v, float) else str(v)

        rows = [[cell(m.get("name")), cell(m.get("kind")), cell(m.get("env_id")), cell(m.get("control_mode")),
                 f"{cell(m.get('obs_dim'))}/{cell(m.get('action_dim'))}", cell(m.get("nfe_per_action")),
                 cell(m.get("sampler")), cell(",".join(m.get("replicas") or []))] for m in models]
        print(format_table(["model", "kind", "env id", "control mode", "obs/act", "NFE/action", "sampler", "replicas"], rows))
        return 0

    if args.ckpt:
        return _run_inprocess(args)
    if args.init or args.json is not None:
        _err("--init goes with --ckpt, --json with --ckpt or --list-models")
        return EXIT_USAGE
    if not args.env:
        _err("--env is required (or --compare / --list-models / --ckpt)")
        return EXIT_USAGE
    for name in ("episodes", "sessions"):
        if getattr(args, name) < 1:
            _err(f"--{name} must be >= 1")
            return EXIT_USAGE
    if args.max_steps is not None and args.max_steps < 1:
        _err("--max-steps must be >= 1")
        return EXIT_USAGE
    if not args.retry_s >= 0:
        _err("--retry-s must be >= 0")
        return EXIT_USAGE
    if args.rate and not args.realtime:
        _err("--rate needs --realtime (lock-step runs judge replies against the env's own control rate)")
        return EXIT_USAGE
    if args.rate and any(r <= 0 for r in args.rate):
        _err("--rate values must be > 0")
        return EXIT_USAGE
    if args.obs == "state" and (args.camera or args.size is not None):
        _err("--camera and --size go with --obs rgb|rgbd")
        return EXIT_USAGE
    if args.size is not None and not 8 <= args.size <= 1024:
        _err("--size must be in [8, 1024] pixels")
        return EXIT_USAGE

    from rnrdp_sim.check import ModelMismatch, choose_model, env_problems, mismatch_message
    from rnrdp_sim.envs import EnvSpec, EnvUnavailable, check_available, make_env, resolve_env

    try:
        spec = resolve_env(args.env, control_mode=args.control_mode, max_episode_steps=args.max_steps)
        check_available(spec)  # before the server is asked anything
    except EnvUnavailable as e:
        _err(str(e))
        return EXIT_UNAVAILABLE

    try:
        from rnrdp_client import PolicyClient
        from rnrdp_client.client import check_server
    except ImportError as e:
        _err(f"the client library rnrdp_client is missing ({e}); install it with pip install -e '.[client]'")
        return EXIT_UNAVAILABLE
    try:
        check_server(args.server)
    except ValueError as e:
        _err(f"--server: {e}")
        return EXIT_USAGE

    from rnrdp_sim.visual import format_spec, make_camera_env, obs_choice_from_spec, obs_spec_of_model, spec_mismatch

    n_workers = min(args.sessions, args.episodes)
    envs: list = []
    choice = None
    if args.obs != "state":
        try:
            choice = obs_choice_from_spec({}, spec.family, args.obs, args.camera, args.size or 84)
        except ValueError as e:
            _err(f"--camera: {e}")
            return EXIT_USAGE

    def build(spec):
        return make_env(spec) if choice is None else make_camera_env(spec, choice)

    try:
        # 1. The simulator first (a missing Vulkan device or asset is reported whatever the
        #    server's state), unless the env's control mode or image size is to come from the model.
        early = (spec.family == "adroit" or spec.control_mode is not None) and (
            args.obs == "state" or (args.size is not None and args.camera is not None))
        if early:
            try:
                envs.append(build(spec))
            except EnvUnavailable as e:
                _err(str(e))
                return EXIT_UNAVAILABLE

        # 2. Which model, and does its declared env fit?
        try:
            models = _list_models(args.server, args.retry_s, api_key=args.api_key, **_zenoh_kw(args))
        except Exception as e:  # noqa: BLE001
            if not _is_server_error(e):
                raise
            _err(_server_error_message(args.server, e))
            return EXIT_SERVER
        try:
            meta = dict(choose_model(models, spec, args.model))
        except ModelMismatch as e:
            _err(str(e))
            return EXIT_MISMATCH
        model_obs = obs_spec_of_model(meta)
        if not early:
            if meta.get("control_mode"):
                spec = EnvSpec(**{**spec.__dict__, "control_mode": meta["control_mode"]})
            if choice is not None:  # camera and size as the model takes them, unless given
                choice = obs_choice_from_spec(model_obs, spec.family, args.obs, args.camera, args.size)
            try:
                envs.append(build(spec))
            except EnvUnavailable as e:
                _err(str(e))
                return EXIT_UNAVAILABLE

        # 3. The live env's observation and dims against the model's, then one env per session.
        env_obs = getattr(envs[0], "obs_spec", None) or {"state": ((envs[0].obs_dim,), "float32")}
        # (state against state: env_problems below names every dim that differs, actions too)
        diff = spec_mismatch(model_obs, env_obs) if len(model_obs) > 1 or len(env_obs) > 1 else None
        if diff:
            fit = obs_choice_from_spec(model_obs, spec.family)
            _err(f"model {meta.get('name')!r} takes {format_spec(model_obs)}, but {spec.name} with --obs {args.obs} "
                 f"gives {format_spec(env_obs)} ({diff}): run with {fit or '--obs state'}")
            return EXIT_MISMATCH
        probs = env_problems(meta, envs[0])
        if probs:
            _err(mismatch_message(meta, envs[0].spec.env_id, probs))
            return EXIT_MISMATCH
        try:
            while len(envs) < n_workers:
                envs.append(build(spec))
        except EnvUnavailable as e:
            _err(str(e))
            return EXIT_UNAVAILABLE
        return _run(args, spec, meta, envs, PolicyClient, argv)
    finally:
        for env in envs:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass


def wire_line(w: dict[str, Any], rtt_p50: float | None) -> str:
    """One line: bytes per act, and the images' encode + decode time against the round trip."""
    line = f"wire: {w['request_bytes']:,} B per act request"
    if w["image_bytes"]:
        line += (f" ({w['image_bytes']:,} B of images; state alone {w['state_request_bytes']:,} B); images' encode + "
                 f"decode {w['image_codec_ms']:.3f} ms")
        if rtt_p50:
            line += f" = {100 * w['image_codec_ms'] / rtt_p50:.2f}% of the {rtt_p50:.1f} ms median round trip"
    return line


def _run(args, spec, meta: dict[str, Any], envs: list, PolicyClient, argv) -> int:
    from rnrdp_sim.report import (
        RateRun, build_report, compare_rows, format_table, mode_label, outage_line, outage_report, transport_of,
        write_outputs,
    )
    from rnrdp_sim.runner import RunAborted, RunSpec, run_episodes

    env0 = envs[0]
    max_steps = args.max_steps or env0.max_episode_steps
    rates = list(args.rate) if (args.realtime and args.rate) else [env0.control_hz]
    model_name = meta.get("name")
    seen_meta: dict[str, Any] = {}
    meta_lock = threading.Lock()
    clients: list = []  # every session's client, for its outage record

    def make_client(session: int, seed: int):
        # auto_recover: a session lost mid-run (evicted, or the server restarted) is re-created and re-laddered
        c = PolicyClient(args.server, model=model_name, seed=seed, timeout_s=args.timeout, wait=args.wait, **_zenoh_kw(args),
                         auto_recover=True, retry_s=args.retry_s, api_key=args.api_key)
        with meta_lock:
            clients.append(c)
            if not seen_meta:
                try:
                    seen_meta.update(dict(c.metadata))
                except Exception:  # noqa: BLE001 - the /models entry is enough
                    pass
        return c

    runs: list[RateRun] = []
    for rate in rates:
        deadline_ms = 1000.0 / rate
        # a real-time loop waits for a reply as long as the client may spend retrying
        rs = RunSpec(episodes=args.episodes, seed=args.seed, max_steps=max_steps, sessions=args.sessions,
                     realtime=args.realtime, rate_hz=rate, deadline_ms=deadline_ms, timeout_s=args.timeout + args.retry_s)
        mode = f"real-time {rate:g} Hz" if args.realtime else "lock-step"
        bar = _progress(args.episodes, f"{spec.name} {mode}", args.no_progress)
        lock = threading.Lock()
        tally = {"ok": 0, "n": 0}

        def on_episode(r, bar=bar, lock=lock, tally=tally):
            with lock:
                tally["n"] += 1
                tally["ok"] += int(r.success)
                if bar is not None:
                    bar.set_postfix(success=f"{tally['ok']}/{tally['n']}", refresh=False)
                    bar.update(1)

        t0 = time.perf_counter()
        try:
            eps = run_episodes(lambda: None, make_client, rs, envs=envs[: max(1, min(args.sessions, args.episodes))],
                               on_episode=on_episode)
        except RunAborted as e:
            cause = e.__cause__ or e
            _err(_server_error_message(args.server, cause) if _is_server_error(cause) else f"run aborted: {e}")
            return EXIT_SERVER
        except Exception as e:  # noqa: BLE001
            if not _is_server_error(e):
                raise
            _err(_server_error_message(args.server, e))
            return EXIT_SERVER
        finally:
            if bar is not None:
                bar.close()
        runs.append(RateRun(rate_hz=rate, deadline_ms=deadline_ms, episodes=eps, wall_s=time.perf_counter() - t0))

    from rnrdp_sim.visual import wire_cost

    wire = wire_cost(env0.reset(args.seed), model_name)
    model_info = {**meta, **seen_meta}
    env_info = env0.describe()
    mode = "realtime" if args.realtime else "sync"  # report.json's value (older reports too); shown as mode_label()
    settings = {"episodes": args.episodes, "seed": args.seed, "sessions": args.sessions, "max_steps": max_steps,
                "rates_hz": rates, "timeout_s": args.timeout, "retry_s": args.retry_s, "realtime": args.realtime}
    report = build_report(env=env_info, model=model_info, server=args.server, mode=mode, runs=runs,
                          settings=settings, argv=redact_argv(list(argv) if argv is not None else sys.argv[1:], args.api_key))
    report["outages"] = outage_report(clients)
    p50 = ((report["runs"][0].get("summary") or {}).get("latency_ms") or {}).get("p50") if report.get("runs") else None
    wire["image_codec_share_of_rtt_p50"] = wire["image_codec_ms"] / p50 if p50 else None
    report["wire"] = wire
    out = Path(args.out) if args.out else Path("runs") / "client" / (
        f"{_slug(spec.name)}-{_slug(model_name)}-{transport_of(args.server)}-{mode_label(report)}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    write_outputs(report, runs, out, plots=not args.no_plots)
    header, rows = compare_rows([(out.name, report)])
    print(format_table(header, rows))
    if report["outages"]["count"] or report["outages"]["recoveries"]:
        print(outage_line(report["outages"]))
    print(wire_line(wire, p50))
    if env_info.get("assets"):
        print(f"assets: {env_info['assets']} for {env_info['env_id']}")
    print(f"report: {out / 'report.json'}")
    for what, plot in report.get("plots", {}).items():
        print(f"plot ({what.replace('_', ' ')}): {plot['path']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
