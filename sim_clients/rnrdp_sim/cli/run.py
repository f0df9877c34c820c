"""``rnrdp-client run --env ENV --server URL``: simulator episodes against a running
``rnrdp-serve``, one action per observation; reports success, latency and deadline misses.

The steps: resolve the env (and check that its simulator is there) before the server is
asked anything, pick the served model that fits it, check the live env's observation and
dims against the model's, then run the episodes at each rate and write the report.

A ManiSkill2 env run from an environment without mani_skill2 (the main ``.venv``) re-runs
the same command line with ``.venv-ms2/bin/rnrdp-client`` (:func:`rerun_in_maniskill2_venv`).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from rnrdp_sim.cli.common import (
    EXIT_MISMATCH, EXIT_SERVER, EXIT_UNAVAILABLE, EXIT_USAGE, add_env, add_episode_options, add_obs_options,
    add_progress, add_server_options, check_api_key, err, fetch_models, is_server_error, number,
    check_server_arg, server_error_message, zenoh_kw,
)

HELP = "run simulator episodes against a running rnrdp-serve (success, latency, deadline misses)"
MAX_ADDED_LATENCY_MS = 60_000.0  # a minute: far past any control period, short of a hang


def add_own_options(p: argparse.ArgumentParser) -> None:
    """The options only run has (the flat legacy form takes them too)."""
    p.add_argument("--model", default=None, help="served model name (default: the one that fits the env)")
    p.add_argument("--sessions", type=number(int, "--sessions", ge=1), default=1,
                   help="episodes run concurrently, one server session each")
    p.add_argument("--realtime", action="store_true",
                   help="step the env on the wall clock; a late action means the previous one is held")
    p.add_argument("--rate", type=number(float, "--rate values", gt=0), nargs="+", metavar="HZ",
                   help="control rate(s) for --realtime (default: the env's, Adroit 100, ManiSkill 20)")
    p.add_argument("--added-latency-ms", type=number(float, "--added-latency-ms", ge=0, le=MAX_ADDED_LATENCY_MS,
                                                     unit=" ms", show=True),
                   default=0.0, metavar="D",
                   help="with --realtime: deliver every reply D ms after it arrived, as a network hop would (the "
                        "round trips recorded include it; default 0)")
    p.add_argument("--acts-in-flight", type=number(int, "--acts-in-flight", ge=1, le=64, show=True), default=1,
                   metavar="K",
                   help="with --realtime: send each tick's observation while fewer than K requests of the session are "
                        "in flight, each on its own connection, and apply the newest reply (the server needs "
                        "rnrdp-serve --acts-in-flight K or more; default 1: wait for each reply)")
    p.add_argument("--control-mode", default=None, help="override the env's control mode (ManiSkill)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for one reply")
    p.add_argument("--wait", choices=("auto", "spin", "block"), default="auto",
                   help="how the client waits for a reply: auto (default: poll up to 50 ms while a core is spare, "
                        "then sleep), spin (always poll: one busy core per waiting session) or block (always sleep)")
    p.add_argument("--out", default=None, help="output folder (default runs/client/ENV-MODEL-TRANSPORT-MODE-TIME)")
    p.add_argument("--no-plots", action="store_true")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_env(p, required=True)
    add_server_options(p)
    add_own_options(p)
    add_episode_options(p)
    add_obs_options(p)
    add_progress(p)


def check(p: argparse.ArgumentParser, args) -> None:
    """The rules between options (each option's own range is its ``type=``)."""
    if args.rate and not args.realtime:
        p.error("--rate needs --realtime (lock-step runs judge replies against the env's own control rate)")
    if args.added_latency_ms and not args.realtime:
        p.error(f"--added-latency-ms {args.added_latency_ms:g} needs --realtime (in lock-step the sim waits anyway)")
    if args.acts_in_flight > 1 and not args.realtime:
        p.error(f"--acts-in-flight {args.acts_in_flight} needs --realtime (in lock-step each act waits for its reply)")
    if args.obs == "state" and (args.camera or args.size is not None):
        p.error("--camera and --size go with --obs rgb|rgbd")


def redact_argv(argv: list[str], secret: str | None) -> list[str]:
    """``argv`` with the API key ``secret`` (however the option was spelled) replaced, for the report."""
    if not secret:
        return argv
    return [a.replace(secret, "***") for a in argv]


def wire_line(w: dict[str, Any], rtt_p50: float | None) -> str:
    """One line: bytes per act, and the images' encode + decode time against the round trip."""
    line = f"wire: {w['request_bytes']:,} B per act request"
    if w["image_bytes"]:
        line += (f" ({w['image_bytes']:,} B of images; state alone {w['state_request_bytes']:,} B); images' encode + "
                 f"decode {w['image_codec_ms']:.3f} ms")
        if rtt_p50:
            line += f" = {100 * w['image_codec_ms'] / rtt_p50:.2f}% of the {rtt_p50:.1f} ms median round trip"
    return line


def _slug(s: Any) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", str(s)).strip("-") or "x"


def _progress(total: int, desc: str, disable: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a declared dependency
        return None
    return tqdm(total=total, desc=desc, unit="ep", disable=disable, file=sys.stderr, dynamic_ncols=True)


def rerun_in_maniskill2_venv(spec, argv: list[str]) -> int:
    """This command again, ``rnrdp-client ARGV``, with ``.venv-ms2``'s interpreter.

    When this process is that command (its own ``sys.argv``), it becomes the other one
    (``os.execve``): the same PID, terminal and working folder, so Ctrl-C and a
    supervisor's signals reach the ManiSkill2 client itself, its exit code is the
    command's, and a relative ``--out`` lands where it would have.  (A child would need
    every signal forwarded, and ``subprocess.run`` kills its child 0.25 s after Ctrl-C,
    before the client has closed its server session.)  Called from Python (``main(argv)``
    in a test or a notebook) the caller's process must live on, so there it is a child
    with this process's stdin, stdout and stderr, and its exit code is returned.
    Raises :class:`~rnrdp_sim.envs.EnvUnavailable` (one line) when there is no ``.venv-ms2``.
    """
    from rnrdp_sim.envs import MS2_RERUN_VAR, EnvUnavailable, maniskill2_client, maniskill2_setup_command

    exe = maniskill2_client(spec)
    err(f"{spec.name} runs on ManiSkill2 (sapien 2): re-running this command with {exe}")
    env = {**os.environ, MS2_RERUN_VAR: "1"}
    cmd = [str(exe), *argv]
    try:
        if sys.argv[1:] == argv:
            sys.stdout.flush()
            os.execve(cmd[0], cmd, env)
        child = subprocess.Popen(cmd, env=env)
    except OSError as e:  # a broken .venv-ms2 (its interpreter gone, say)
        raise EnvUnavailable(f"cannot run {exe} ({e}): repair .venv-ms2 with `{maniskill2_setup_command()}`") from None
    with child:
        try:
            rc = child.wait()
        except KeyboardInterrupt:
            # a terminal's Ctrl-C reached the child too: give it time to close its session
            try:
                rc = child.wait(10.0)
            except subprocess.TimeoutExpired:
                child.send_signal(signal.SIGINT)
                rc = child.wait()
    return rc if rc >= 0 else 128 - rc  # killed by signal N: the shell's 128 + N


def run(args) -> int:
    rc = check_api_key(args)
    if rc:
        return rc
    from rnrdp_sim.envs import EnvUnavailable, check_available, needs_maniskill2_venv, resolve_env

    try:
        spec = resolve_env(args.env, control_mode=args.control_mode, max_episode_steps=args.max_steps)
        if needs_maniskill2_venv(spec):
            return rerun_in_maniskill2_venv(spec, list(args.argv))
        check_available(spec)  # before the server is asked anything
    except EnvUnavailable as e:
        err(str(e))
        return EXIT_UNAVAILABLE

    rc = check_server_arg(args)
    if rc:
        return rc
    from rnrdp_client import PolicyClient

    envs: list = []
    try:
        found = _model_and_envs(args, spec, envs)
        if isinstance(found, int):
            return found
        spec, meta = found
        return _episodes(args, spec, meta, envs, PolicyClient)
    finally:
        for env in envs:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass


def _model_and_envs(args, spec, envs: list):
    """``(spec, model entry)`` with ``envs`` filled, one env per concurrent session, or an
    exit code after a one-line error.  ``spec`` takes the model's control mode where the
    command line leaves it open."""
    from rnrdp_sim.check import ModelMismatch, choose_model, env_problems, mismatch_message
    from rnrdp_sim.envs import EnvSpec, EnvUnavailable, make_env
    from rnrdp_sim.visual import format_spec, make_camera_env, obs_choice_from_spec, obs_spec_of_model, spec_mismatch

    n_workers = min(args.sessions, args.episodes)
    choice = None
    if args.obs != "state":
        try:
            choice = obs_choice_from_spec({}, spec.family, args.obs, args.camera, args.size or 84)
        except ValueError as e:
            err(f"--camera: {e}")
            return EXIT_USAGE

    def build(spec):
        return make_env(spec) if choice is None else make_camera_env(spec, choice)

    # 1. The simulator first (a missing Vulkan device or asset is reported whatever the
    #    server's state), unless the env's control mode or image size is to come from the model.
    early = (spec.family == "adroit" or spec.control_mode is not None) and (
        args.obs == "state" or (args.size is not None and args.camera is not None))
    if early:
        try:
            envs.append(build(spec))
        except EnvUnavailable as e:
            err(str(e))
            return EXIT_UNAVAILABLE

    # 2. Which model, and does its declared env fit?
    models = fetch_models(args)
    if isinstance(models, int):
        return models
    try:
        meta = dict(choose_model(models, spec, args.model))
    except ModelMismatch as e:
        err(str(e))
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
            err(str(e))
            return EXIT_UNAVAILABLE

    # 3. The live env's observation and dims against the model's, then one env per session.
    env_obs = getattr(envs[0], "obs_spec", None) or {"state": ((envs[0].obs_dim,), "float32")}
    # (state against state: env_problems below names every dim that differs, actions too)
    diff = spec_mismatch(model_obs, env_obs) if len(model_obs) > 1 or len(env_obs) > 1 else None
    if diff:
        fit = obs_choice_from_spec(model_obs, spec.family)
        err(f"model {meta.get('name')!r} takes {format_spec(model_obs)}, but {spec.name} with --obs {args.obs} "
            f"gives {format_spec(env_obs)} ({diff}): run with {fit or '--obs state'}")
        return EXIT_MISMATCH
    probs = env_problems(meta, envs[0])
    if probs:
        err(mismatch_message(meta, envs[0].spec.env_id, probs))
        return EXIT_MISMATCH
    try:
        while len(envs) < n_workers:
            envs.append(build(spec))
    except EnvUnavailable as e:
        err(str(e))
        return EXIT_UNAVAILABLE
    return spec, meta


def _episodes(args, spec, meta: dict[str, Any], envs: list, PolicyClient) -> int:
    """The episodes at each control rate, then the report, its table and plots."""
    from rnrdp_sim.report import RateRun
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
        c = PolicyClient(args.server, model=model_name, seed=seed, timeout_s=args.timeout, wait=args.wait,
                         **zenoh_kw(args), auto_recover=True, retry_s=args.retry_s, api_key=args.api_key)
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
                     realtime=args.realtime, rate_hz=rate, deadline_ms=deadline_ms,
                     timeout_s=args.timeout + args.retry_s, added_latency_ms=args.added_latency_ms,
                     acts_in_flight=args.acts_in_flight)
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
            err(server_error_message(args.server, cause) if is_server_error(cause) else f"run aborted: {e}")
            return EXIT_SERVER
        except Exception as e:  # noqa: BLE001
            if not is_server_error(e):
                raise
            err(server_error_message(args.server, e))
            return EXIT_SERVER
        finally:
            if bar is not None:
                bar.close()
        runs.append(RateRun(rate_hz=rate, deadline_ms=deadline_ms, episodes=eps, wall_s=time.perf_counter() - t0))
    _report(args, spec, model_name, {**meta, **seen_meta}, env0, runs, rates, max_steps, clients)
    return 0


def mark_added_latency(report: dict[str, Any], ms: float) -> None:
    """``added_latency_ms`` in ``report`` at the top, in each run and its summary, and in
    each episode's record: every figure there was measured with it."""
    report["added_latency_ms"] = ms
    for run in report.get("runs", []):
        run["added_latency_ms"] = ms
        run["summary"]["added_latency_ms"] = ms
        for ep in run.get("episodes", []):
            ep["added_latency_ms"] = ms


def _report(args, spec, model_name: str | None, model_info: dict[str, Any], env0, runs: list, rates: list[float],
            max_steps: int, clients: list) -> None:
    """Write report.json, the steps CSV and the plots; print the table and where they are."""
    from rnrdp_sim.report import (
        build_report, compare_rows, format_table, mode_label, outage_line, outage_report, transport_of, write_outputs,
    )
    from rnrdp_sim.visual import wire_cost

    wire = wire_cost(env0.reset(args.seed), model_name)
    env_info = env0.describe()
    mode = "realtime" if args.realtime else "sync"  # report.json's value (older reports too); shown as mode_label()
    settings = {"episodes": args.episodes, "seed": args.seed, "sessions": args.sessions, "max_steps": max_steps,
                "rates_hz": rates, "timeout_s": args.timeout, "retry_s": args.retry_s, "realtime": args.realtime,
                "added_latency_ms": args.added_latency_ms, "acts_in_flight": args.acts_in_flight}
    report = build_report(env=env_info, model=model_info, server=args.server, mode=mode, runs=runs,
                          settings=settings, argv=redact_argv(list(args.argv), args.api_key))
    mark_added_latency(report, args.added_latency_ms)
    report["outages"] = outage_report(clients)
    p50 = ((report["runs"][0].get("summary") or {}).get("latency_ms") or {}).get("p50") if report.get("runs") else None
    wire["image_codec_share_of_rtt_p50"] = wire["image_codec_ms"] / p50 if p50 else None
    report["wire"] = wire
    out = Path(args.out) if args.out else Path("runs") / "client" / (
        f"{_slug(spec.name)}-{_slug(model_name)}-{transport_of(args.server)}-{mode_label(report)}-"
        f"{time.strftime('%Y%m%d-%H%M%S')}"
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
