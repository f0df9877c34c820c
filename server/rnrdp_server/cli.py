"""``rnrdp-serve``: the long-lived policy server.

::

    rnrdp-serve --ckpt relocate.pt [--ckpt door.pt ...] [--ckpt NAME=PATH[:SAMPLER] ...]
                [--dp-samplers ddim8 | ddpm,ddim8 | ddim8,ddim8-async,ddim8-rtc] [--dp-action-horizon 1,8]
                [--rnrdp-modes relay,pipelined,lookahead] [--delay-steps auto|N] [--expected-latency-ms 0]
                [--rtc-overlap N] [--rtc-beta 5]
                [--http HOST:PORT | --no-http] [--zenoh] [--zenoh-mode peer|client]
                [--zenoh-connect ENDPOINT ...] [--zenoh-listen ENDPOINT ...]
                [--zenoh-no-multicast | --zenoh-multicast] [--zenoh-prefix rnrdp] [--zenoh-config FILE]
                [--openpi-ws HOST:PORT] [--openpi-model NAME] [--openpi-obs-map FILE]
                [--device auto|cpu|cuda[:N]] [--init ladder|ladder-matched|noise] [--cpu-shards N] [--min-shard 4] [--torch-threads N]
                [--max-batch 32] [--precision auto|fp32|bf16] [--runtime torch|openvino|onnxruntime]
                [--max-wait-ms 2] [--max-wait-frac 0.15] [--no-compile] [--no-inline] [--max-sessions 10000]
                [--session-ttl-s 600] [--max-body-bytes 4194304] [--body-timeout-s 10]
                [--api-keys FILE] [--max-sessions-per-key N]
                [--forward-delay-ms 0] [--debug]

The CLI only parses: the flags become one :class:`~rnrdp_server.config.ServerConfig`
(:mod:`rnrdp_server.args`), :mod:`rnrdp_server.loading` turns its model specs into served
models, and :func:`serve` starts the engine and the transports.

Model specs (``--ckpt``) are described in :mod:`rnrdp_server.config`.  Once everything
listens the server prints one line to stdout::

    rnrdp-serve ready http=http://127.0.0.1:8000 zenoh=rnrdp models=relocate-rnrdp,...

``--http HOST:0`` picks a free port (the ready line names it).  DP checkpoints are served with
DDIM-8 unless told otherwise (``--dp-samplers ddpm,ddim8`` adds DDPM).  Errors are one line on
stderr (exit 2); ``--debug`` shows the traceback instead.
``--api-keys FILE`` (or ``RNRDP_API_KEYS_FILE``) turns on API keys (:mod:`rnrdp_server.auth`);
SIGHUP re-reads the file.  Without it the server is open to anyone who can reach it and
says so once at start.
``--forward-delay-ms MS`` (old name ``--debug-forward-delay-ms``) is a **benchmark knob**:
every forward takes MS milliseconds longer, standing in for slower hardware, so real-time
clients and ``bench/delay_sweep.py --axis forward`` can try a policy at the latency of a
smaller machine.  Never use it in production.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
import socket
import sys
import threading
import time

from rnrdp_server.args import argv_of, build_parser, server_config
from rnrdp_server.auth import KeyRing
from rnrdp_server.config import ServerConfig, SpecError, ZenohConfig, parse_host_port
from rnrdp_server.loading import apply_precisions, load_models, load_served, resolve_device, torch_device_type

# load_models, apply_precisions, resolve_device, torch_device_type moved to rnrdp_server.loading,
# and build_parser, server_config, argv_of to rnrdp_server.args; they stay importable from here
# for the code and tests that import them so
__all__ = ["build_parser", "main", "serve", "server_config", "argv_of", "bind_http", "listen_http", "resolve_device",
           "load_models", "apply_precisions", "torch_device_type"]

log = logging.getLogger("rnrdp_server")


def main(argv: list[str] | None = None) -> int:
    # Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning, for anyone who
    # asks for --torch-threads > 1.  On a small machine shared with simulators and other
    # processes, spinning teams starve each other (forwards 10-100x slower); an explicit
    # OMP_WAIT_POLICY in the environment wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        # the device first: a machine without CUDA is said before any other complaint
        cfg = server_config(args, device=resolve_device(args.device))
        return serve(cfg, log_level=args.log_level)
    except (SpecError, ValueError) as e:
        if args.debug:  # the traceback, as Python prints it
            raise
        print(f"rnrdp-serve: error: {e}", file=sys.stderr)
        return 2


def serve(cfg: ServerConfig, log_level: str = "info") -> int:
    """Run the server of ``cfg`` until SIGINT / SIGTERM; SpecError (before anything is
    served) for what cannot be served as configured."""
    import torch

    sys.setswitchinterval(max(cfg.switch_interval_ms, 0.05) / 1000.0)
    device = resolve_device(cfg.device)
    # Parallelism comes from shards (see the engine); each forward runs on one intra-op thread.
    torch.set_num_threads(cfg.torch_threads or 1)
    keys = _key_ring(cfg.api_keys)  # a bad keys file is said before the models load
    _check_state_dir(cfg.engine.state_dir)
    sock = bind_http(cfg.http.bind) if cfg.http.enabled else None  # a busy port is said before the models load
    try:
        return _serve_models(cfg, device, sock, keys, log_level)
    finally:
        if sock is not None:
            sock.close()


def _check_state_dir(path: str | None) -> None:
    """An unusable ``--state-dir`` is said before the models load (SpecError)."""
    if path is None:
        return
    from rnrdp_server.state_store import StateDir

    try:
        StateDir(path, "check")
    except OSError as e:
        raise SpecError(f"--state-dir {path}: {e.strerror or e}") from None


def _listen_error(addr: str, e: OSError) -> SpecError:
    if e.errno == errno.EADDRINUSE:
        why = "the port is in use (another rnrdp-serve?); pick another port, or port 0 for any free one"
    else:
        why = e.strerror or str(e)
    return SpecError(f"--http {addr}: cannot listen there: {why}")


def bind_http(addr: str) -> socket.socket:
    """A socket bound to ``--http HOST:PORT`` (port 0: any free one), made before any model
    loads so that a busy port is reported at once (SpecError).  Until :func:`listen_http`
    connections to it are refused, as before the server is up."""
    host, port = parse_host_port(addr)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)  # proto set: asyncio then sets TCP_NODELAY
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise _listen_error(addr, e) from None
    sock.set_inheritable(True)
    return sock


def listen_http(sock: socket.socket, addr: str) -> None:
    try:
        sock.listen(2048)
    except OSError as e:  # another process bound the port too and listened first
        raise _listen_error(addr, e) from None


def _key_ring(path: str | None) -> KeyRing:
    """The API keys; SIGHUP re-reads them.  Without a file: one warning, an open server."""
    keys = KeyRing(path)
    if keys.enabled:
        log.info("API keys: %d from %s (SIGHUP re-reads it)", len(keys.names()), path)
    else:
        log.warning("no --api-keys: the server is open, any client that reaches it may use, reset or delete any session")
    signal.signal(signal.SIGHUP, lambda *_: keys.reload())
    return keys


def _serve_models(cfg: ServerConfig, device: str, sock: socket.socket | None, keys: KeyRing, log_level: str) -> int:
    from rnrdp_server.engine import Engine

    models = load_served(cfg, device)
    if cfg.engine.forward_delay_ms:
        log.warning(
            "BENCHMARK KNOB ACTIVE: every forward takes %.1f ms longer (--forward-delay-ms)", cfg.engine.forward_delay_ms
        )
    engine = Engine(models, cfg.engine)
    engine.start()
    zfront = ofront = None
    try:
        if cfg.zenoh.enabled:
            zfront = _start_zenoh(engine, cfg.zenoh, keys)
        if cfg.openpi.enabled:
            from rnrdp_server.openpi_ws import OpenpiFrontend

            ofront = OpenpiFrontend(engine, cfg.openpi, keys)
            ofront.start()
        names = ",".join(engine.runners)
        stopper = Stopper(engine, zfront)

        def ready(url: str | None) -> None:
            engine.migrator.serving()  # another replica may now send this one's sessions back here
            _ready(url, zfront, names, device, engine.replica_id, ofront.url if ofront is not None else None)

        if sock is None:
            ready(None)
            stop = threading.Event()
            stopper.install(stop.set)
            stop.wait()
            stopper.wait()
        else:
            _run_http(engine, cfg, sock, keys, log_level, ready, stopper)
    finally:
        if ofront is not None:
            ofront.stop()
        if zfront is not None:
            zfront.stop()
        engine.stop()
    return 0


def _start_zenoh(engine, z: ZenohConfig, keys: KeyRing):
    from rnrdp_server.zenoh_transport import ZenohFrontend, make_config

    conf = make_config(
        mode=z.mode, connect=z.connect, listen=z.listen, multicast_scouting=z.multicast_scouting, config_file=z.config_file
    )
    front = ZenohFrontend(engine, conf, prefix=z.prefix, keys=keys)
    front.start()
    return front


DRAIN_LINGER_S = 1.5  # after a hand-off, how long the moved sessions' requests are still answered "moved to R"


class Stopper:
    """SIGINT / SIGTERM: without ``--state-dir`` stop at once (the acts in flight are
    answered or refused); with it, drain first (:meth:`rnrdp_server.engine.Engine.drain`),
    handing sessions to other replicas over Zenoh when there are any, then stop.  A second
    signal stops at once."""

    def __init__(self, engine, zfront):
        self.engine = engine
        self.zfront = zfront
        self._exit = None
        self._thread: threading.Thread | None = None

    def install(self, exit_now) -> None:
        self._exit = exit_now
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.signalled())

    def signalled(self) -> None:
        if self._thread is not None or not self.engine.cfg.state_dir:
            self._exit()
            return
        self._thread = threading.Thread(target=self._drain_then_exit, name="rnrdp-drain", daemon=True)
        self._thread.start()

    def _drain_then_exit(self) -> None:
        try:
            handoff = self.zfront.handoff if self.zfront is not None else None
            out = self.engine.drain(handoff)
            if out["handed_off"]:
                time.sleep(DRAIN_LINGER_S)
        except Exception:  # noqa: BLE001 - the process must still stop
            log.exception("drain failed")
        finally:
            self._exit()

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()


def _run_http(engine, cfg: ServerConfig, sock: socket.socket, keys: KeyRing, log_level: str, on_ready,
              stopper: Stopper) -> None:
    """Serve HTTP on the bound ``sock`` until a signal; ``on_ready(url)`` once uvicorn listens."""
    import uvicorn

    from rnrdp_server.http_app import build_app
    from rnrdp_server.http_conn import head_timeout_protocol

    host, _ = cfg.http.host_port
    port = sock.getsockname()[1]
    listen_http(sock, cfg.http.bind)
    config = uvicorn.Config(
        build_app(engine, keys),
        http=head_timeout_protocol(cfg.engine.body_timeout_s, cfg.engine.max_body_bytes),  # heads and drains: the body's deadline
        log_level=log_level if log_level != "info" else "warning",
        access_log=cfg.http.access_log,
        timeout_keep_alive=cfg.http.keep_alive_s,
        lifespan="off",
    )
    server = _UvicornServer(config)
    stopper.install(server.request_exit)
    url_host = f"[{host}]" if sock.family == socket.AF_INET6 else host
    threading.Thread(target=_announce_when_started, args=(server, f"http://{url_host}:{port}", on_ready), daemon=True).start()
    server.run(sockets=[sock])
    stopper.wait()


def _uvicorn_server_class():
    import contextlib

    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn re-raises SIGTERM after its graceful shutdown, which skips our own cleanup
        and exits with -15; we handle the signals ourselves and exit 0."""

        @contextlib.contextmanager
        def capture_signals(self):
            yield

        def install_signal_handlers(self) -> None:  # older uvicorn
            pass

        def request_exit(self) -> None:
            if self.should_exit:
                self.force_exit = True
            self.should_exit = True

    return Server


def _UvicornServer(config):
    return _uvicorn_server_class()(config)


def _announce_when_started(server, url: str, on_ready) -> None:
    import time

    while not server.started:
        if server.should_exit:
            return
        time.sleep(0.01)
    on_ready(url)


def _ready(url, zfront, names: str, device: str, replica: str, openpi: str | None = None) -> None:
    parts = ["rnrdp-serve ready"]
    parts.append(f"http={url}" if url else "http=off")
    parts.append(f"zenoh={zfront.prefix}" if zfront is not None else "zenoh=off")
    parts += [f"openpi={openpi}"] if openpi else []
    parts.append(f"models={names}")
    parts.append(f"device={device}")
    parts.append(f"replica={replica}")
    print(" ".join(parts), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
