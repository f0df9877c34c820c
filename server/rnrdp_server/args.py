"""The ``rnrdp-serve`` command line and :class:`~rnrdp_server.config.ServerConfig`, both ways:
:func:`build_parser` and :func:`server_config` turn argv into one validated config, and
:func:`argv_of` turns a config back into the argv that makes it (a rolling upgrade starts
the next replica with it).  :mod:`rnrdp_server.cli` runs what they describe."""

from __future__ import annotations

import argparse
import os

from rnrdp_client.polling import usable_cores
from rnrdp_server import execution
from rnrdp_server.auth import ENV_VAR
from rnrdp_server.config import (
    INITS,
    RUNTIMES,
    HttpConfig,
    ModelsConfig,
    OpenpiConfig,
    ServeConfig,
    ServerConfig,
    SpecError,
    ZenohConfig,
    parse_action_horizons,
    parse_ckpt_spec,
    parse_samplers,
)
from rnrdp_server.replica import check_replica_id, default_replica_id


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rnrdp-serve",
        description="Serve RNR-DP / Diffusion Policy checkpoints: one session per control loop, one action per observation.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "model specs: --ckpt [NAME=]PATH[:SAMPLER]; SAMPLER = ddpm | ddimN (DP and SDP), cmN (CP), heunN (DP-EDM).\n"
            "  --ckpt dp.pt                            serves <task>-dp-ddim8 (the default sampler)\n"
            "  --ckpt dp.pt --dp-samplers ddpm,ddim8   serves <task>-dp-ddpm and <task>-dp-ddim8 from one file\n"
            "  --ckpt fast=dp.pt:ddim8                 serves 'fast' with DDIM-8\n"
            "  --ckpt sdp.pt                           serves <task>-sdp-ddim8 (Streaming Diffusion Policy, 8 NFEs a plan)\n"
            "  --ckpt edm.pt                           serves <task>-edm-heun80 (DP-EDM, 80 Heun steps: 159 NFEs a chunk)\n"
            "errors are one line on stderr (exit 2); --debug shows the traceback instead"
        ),
    )
    p.add_argument("--ckpt", action="append", required=True, metavar="[NAME=]PATH[:SAMPLER]", help="checkpoint to serve (repeatable)")
    p.add_argument(
        "--dp-samplers", default="ddim8",
        help="samplers for DP and SDP checkpoints given without one (default: ddim8, 8 NFEs per plan; "
             "ddpm,ddim8 adds the 100-NFE DDPM sampler beside it)",
    )
    p.add_argument(
        "--dp-action-horizon", default=None, metavar="T_A[,T_A...]",
        help="DP: actions executed per plan (T_a) instead of each checkpoint's own; a list serves every DP model once "
             "per value (1,8: re-plan every step and every 8); a value other than the checkpoint's adds -ta<T_a> to the name",
    )
    p.add_argument("--init", choices=INITS, default="ladder",
                   help="RNR-DP buffer initialisation: ladder (the release's labels, default), ladder-matched "
                        "(labels that follow the levels the slots hold), noise (no laddering)")
    execution.add_arguments(p)
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:N (default: auto)")
    p.add_argument(
        "--replica-id", default=None, metavar="ID",
        help="this server's name among replicas ([A-Za-z0-9_-], at most 64; default <host>-<pid>-<random>); "
             "give each replica behind an HTTP proxy a fixed one",
    )
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"), help="default: info")
    p.add_argument("--debug", action="store_true", help="on an error, show the traceback instead of the one-line message")
    g = p.add_argument_group("HTTP")
    g.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT", help="listen address (default 127.0.0.1:8000; port 0 = any free)")
    g.add_argument("--no-http", action="store_true", help="do not serve HTTP")
    g.add_argument("--access-log", action="store_true", help="log every HTTP request")
    z = p.add_argument_group("Zenoh")
    z.add_argument("--zenoh", action="store_true", help="serve the API as Zenoh queryables")
    z.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer", help="peer (default) or client of a router")
    z.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument(
        "--zenoh-no-multicast", action="store_true",
        help="multicast scouting off (the default when --zenoh-listen/--zenoh-connect are given)",
    )
    z.add_argument("--zenoh-multicast", action="store_true", help="multicast scouting on even with explicit endpoints")
    z.add_argument("--zenoh-prefix", default="rnrdp", help="key-expression prefix (default rnrdp)")
    z.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config file to start from")
    o = p.add_argument_group("openpi clients (docs: client)")
    o.add_argument("--openpi-ws", default=None, metavar="HOST:PORT", help="also speak openpi's websocket protocol here (port 0 = any free)")
    o.add_argument("--openpi-model", default=None, metavar="NAME", help="the model of a connection that names none")
    o.add_argument("--openpi-obs-map", default=None, metavar="FILE", help="JSON: openpi observation key -> model key (default rule: docs)")
    b = p.add_argument_group("batching and limits")
    d = ServeConfig()
    b.add_argument("--max-batch", type=int, default=d.max_batch, help=f"sessions per forward (default {d.max_batch})")
    b.add_argument(
        "--max-wait-ms", type=float, default=d.max_wait_ms,
        help=f"an idle worker waits this long for a fuller batch, at least (default {d.max_wait_ms:g})",
    )
    b.add_argument(
        "--no-compile", action="store_true",
        help="run forwards through the PyTorch modules (default: their frozen TorchScript graphs, same results, faster)",
    )
    b.add_argument(
        "--runtime", choices=RUNTIMES, default="torch",
        help="what runs the fp32 forward on the CPU: torch (the TorchScript graph), openvino or onnxruntime (the "
             "network exported to ONNX once, cached next to the checkpoint); a runtime whose actions fail the check "
             "against torch is not used (default: torch)",
    )
    b.add_argument(
        "--precision", choices=("auto", "fp32", "bf16"), default="auto",
        help="forward precision: auto (bf16 from the batch size where it measured faster at load, fp32 below), fp32, or "
             "bf16; a network whose bf16 actions fail the check against fp32 stays fp32 (default: auto)",
    )
    b.add_argument("--max-sessions", type=int, default=d.max_sessions, help=f"default {d.max_sessions}")
    b.add_argument(
        "--acts-in-flight", type=int, default=d.acts_in_flight, metavar="N",
        help="acts one session may have at the server at once: an act that comes while its session is busy waits "
             "its turn and is answered in arrival order, up to N - 1 waiting (a client that sends each control "
             "step's observation without waiting for the last reply, across a network round trip longer than the "
             f"period); beyond that, 409 session_busy (default {d.acts_in_flight}: one at a time)",
    )
    b.add_argument("--session-ttl-s", type=float, default=d.session_ttl_s, help=f"evict sessions idle this long (default {d.session_ttl_s:g})")
    b.add_argument(
        "--max-body-bytes", type=int, default=d.max_body_bytes,
        help=f"largest HTTP body or Zenoh payload (default {d.max_body_bytes}); 413 beyond it",
    )
    b.add_argument(
        "--body-timeout-s", type=float, default=d.body_timeout_s,
        help=f"an HTTP request head, and then its body, must each arrive within this long, else the connection is "
             f"closed (a late body gets a 408 first) (default {d.body_timeout_s:g})",
    )
    s = p.add_argument_group("security")
    s.add_argument(
        "--api-keys", default=os.environ.get(ENV_VAR) or None, metavar="FILE",
        help=f"NAME:KEY a line: every request but /healthz needs a key, and a session belongs to the key that made it; "
             f"SIGHUP re-reads it (default: ${ENV_VAR}; without: open to anyone)",
    )
    s.add_argument(
        "--max-sessions-per-key", type=int, default=None, metavar="N",
        help="sessions one API key may hold (429 beyond; without --api-keys all clients count as one) (default: no limit)",
    )
    r = p.add_argument_group("restarts (docs: deploy)")
    r.add_argument(
        "--state-dir", default=None, metavar="DIR",
        help="on SIGTERM, finish the acts in flight and write every session here (or hand it to another replica over "
             "Zenoh); at start, restore them: clients go on where they were (default: sessions die with the process)",
    )
    r.add_argument(
        "--drain-timeout-s", type=float, default=d.drain_timeout_s, metavar="S",
        help=f"on SIGTERM with --state-dir, how long the acts in flight may take to finish (default {d.drain_timeout_s:g})",
    )
    a = p.add_argument_group("advanced (tuning and test hooks; the defaults suit most machines)")
    a.add_argument(
        "--cpu-shards", type=int, default=None,
        help="CPU: split a batched forward into up to N shards run in parallel, one per core (default: the core count)",
    )
    a.add_argument(
        "--min-shard", type=int, default=d.min_shard,
        help=f"sessions per shard, at least (default {d.min_shard}; smaller batches run as one forward)",
    )
    a.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads per forward (default 1 on CPU)")
    a.add_argument(
        "--max-wait-frac", type=float, default=d.max_wait_frac,
        help=f"an idle worker waits for a fuller batch up to this fraction of the last forward's time, when longer "
             f"than --max-wait-ms (default {d.max_wait_frac:g}; 0 = off)",
    )
    a.add_argument(
        "--no-inline", action="store_true",
        help="always hand acts to the model worker thread (default: a lone session's one-NFE Zenoh act runs on the thread that got it)",
    )
    a.add_argument("--no-fast-path", action="store_true", help="serve HTTP acts through FastAPI's router too (slower; same behaviour)")
    a.add_argument("--switch-interval-ms", type=float, default=1.0, help="Python thread switch interval (default 1 ms)")
    a.add_argument(
        "--forward-delay-ms", "--debug-forward-delay-ms", dest="forward_delay_ms", type=float, default=0.0, metavar="MS",
        help="BENCHMARK KNOB: every forward takes MS ms longer, standing in for slower hardware (default 0; never in "
             "production; the old name --debug-forward-delay-ms still works)",
    )
    return p


def _multicast_flag(args) -> bool | None:
    """``--zenoh-multicast`` -> True, ``--zenoh-no-multicast`` -> False, neither -> None."""
    if args.zenoh_multicast and args.zenoh_no_multicast:
        raise SpecError("--zenoh-multicast and --zenoh-no-multicast contradict each other")
    return True if args.zenoh_multicast else False if args.zenoh_no_multicast else None


def _multicast(args) -> bool:
    """Scouting like the client: on with no explicit endpoints, off with them, unless
    ``--zenoh-multicast`` / ``--zenoh-no-multicast`` says otherwise."""
    flag = _multicast_flag(args)
    return flag if flag is not None else not (args.zenoh_listen or args.zenoh_connect)


def server_config(args, device: str | None = None) -> ServerConfig:
    """The :class:`ServerConfig` of parsed ``rnrdp-serve`` arguments; ``device`` the
    resolved ``--device`` (default: as given)."""
    engine = ServeConfig(
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_wait_frac=args.max_wait_frac,
        inline=not args.no_inline,
        max_sessions=args.max_sessions,
        session_ttl_s=args.session_ttl_s,
        max_body_bytes=args.max_body_bytes,
        body_timeout_s=args.body_timeout_s,
        max_sessions_per_key=args.max_sessions_per_key,
        forward_delay_ms=args.forward_delay_ms,
        fast_path=not args.no_fast_path,
        shards=args.cpu_shards if args.cpu_shards is not None else usable_cores(),
        min_shard=args.min_shard,
        replica_id=check_replica_id(args.replica_id) if args.replica_id is not None else default_replica_id(),
        state_dir=args.state_dir,
        drain_timeout_s=args.drain_timeout_s,
        acts_in_flight=args.acts_in_flight,
    )
    return ServerConfig(
        models=ModelsConfig(
            ckpts=tuple(parse_ckpt_spec(s) for s in args.ckpt),
            dp_samplers=tuple(parse_samplers(args.dp_samplers)),
            dp_action_horizons=parse_action_horizons(args.dp_action_horizon),
            init=args.init,
            compile=not args.no_compile,
            **execution.models_fields(args),
        ),
        engine=engine,
        http=HttpConfig(bind=None if args.no_http else args.http, access_log=args.access_log),
        zenoh=ZenohConfig(
            enabled=args.zenoh,
            mode=args.zenoh_mode,
            connect=tuple(args.zenoh_connect),
            listen=tuple(args.zenoh_listen),
            multicast=_multicast_flag(args),
            config_file=args.zenoh_config,
            prefix=args.zenoh_prefix,
        ),
        openpi=OpenpiConfig(bind=args.openpi_ws, model=args.openpi_model, obs_map=args.openpi_obs_map),
        device=device or args.device,
        precision=args.precision,
        runtime=args.runtime,
        api_keys=args.api_keys,
        torch_threads=args.torch_threads,
        switch_interval_ms=args.switch_interval_ms,
    )


def _spec_arg(spec) -> str:
    out = f"{spec.name}={spec.path}" if spec.name is not None else spec.path
    if spec.rnrdp_mode is not None:
        return f"{out}:{spec.rnrdp_mode}"
    return f"{out}:{spec.sampler.suffix}" if spec.sampler is not None else out


def argv_of(cfg: ServerConfig) -> list[str]:
    """The ``rnrdp-serve`` arguments of ``cfg``: :func:`server_config` of them parsed is
    ``cfg`` again (with ``$RNRDP_API_KEYS_FILE`` unset; an empty ``engine.replica_id`` gets a
    fresh default).  ValueError for a setting no flag expresses."""
    e, m, h, z = cfg.engine, cfg.models, cfg.http, cfg.zenoh
    d, dh = ServeConfig(), HttpConfig()
    no_flag = [f"engine.max_tombstones={e.max_tombstones}"] if e.max_tombstones != d.max_tombstones else []
    no_flag += [f"http.keep_alive_s={h.keep_alive_s}"] if h.keep_alive_s != dh.keep_alive_s else []
    no_flag += [f"zenoh.mode={z.mode!r}"] if z.mode not in ("peer", "client") else []
    if no_flag:
        raise ValueError("no rnrdp-serve flag sets " + ", ".join(no_flag))
    out: list[str] = []
    for spec in m.ckpts:
        out += ["--ckpt", _spec_arg(spec)]
    out += ["--dp-samplers", ",".join(x.suffix for x in m.dp_samplers), "--init", m.init]
    if m.dp_action_horizons is not None:
        out += ["--dp-action-horizon", ",".join(map(str, m.dp_action_horizons))]
    out += execution.argv_of(m)
    out += ["--no-compile"] if not m.compile else []
    out += ["--http", h.bind] if h.enabled else ["--no-http"]
    out += ["--access-log"] if h.access_log else []
    if z.enabled:
        out.append("--zenoh")
    out += ["--zenoh-mode", z.mode, "--zenoh-prefix", z.prefix]
    for ep in z.connect:
        out += ["--zenoh-connect", ep]
    for ep in z.listen:
        out += ["--zenoh-listen", ep]
    out += {True: ["--zenoh-multicast"], False: ["--zenoh-no-multicast"], None: []}[z.multicast]
    out += ["--zenoh-config", z.config_file] if z.config_file is not None else []
    for flag, v in (("--openpi-ws", cfg.openpi.bind), ("--openpi-model", cfg.openpi.model), ("--openpi-obs-map", cfg.openpi.obs_map)):
        out += [flag, v] if v is not None else []
    out += [
        "--max-batch", str(e.max_batch), "--max-wait-ms", repr(e.max_wait_ms), "--max-wait-frac", repr(e.max_wait_frac),
        "--max-sessions", str(e.max_sessions), "--session-ttl-s", repr(e.session_ttl_s),
        "--max-body-bytes", str(e.max_body_bytes), "--body-timeout-s", repr(e.body_timeout_s),
        "--forward-delay-ms", repr(e.forward_delay_ms), "--cpu-shards", str(e.shards),
        "--min-shard", str(e.min_shard), "--acts-in-flight", str(e.acts_in_flight),
    ]
    out += ["--max-sessions-per-key", str(e.max_sessions_per_key)] if e.max_sessions_per_key is not None else []
    out += ["--no-inline"] if not e.inline else []
    out += ["--no-fast-path"] if not e.fast_path else []
    out += ["--replica-id", e.replica_id] if e.replica_id else []
    out += ["--state-dir", e.state_dir, "--drain-timeout-s", repr(e.drain_timeout_s)] if e.state_dir else []
    out += ["--device", cfg.device, "--precision", cfg.precision, "--runtime", cfg.runtime,
            "--switch-interval-ms", repr(cfg.switch_interval_ms)]
    out += ["--api-keys", cfg.api_keys] if cfg.api_keys is not None else []
    out += ["--torch-threads", str(cfg.torch_threads)] if cfg.torch_threads is not None else []
    return out
