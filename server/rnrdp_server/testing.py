"""Helpers for tests and benchmarks: tiny checkpoints and a real ``rnrdp-serve`` process.

Not used by the server itself.
"""

from __future__ import annotations

import collections
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The paper's Relocate-sized RNR-DP network (f = 84, C_o = 39, C_a = 30, UNet 64-128-256), the
# benchmarks' model: ``make_checkpoint(path, **RELOCATE_SIZED)``.
RELOCATE_SIZED = dict(obs_dim=39, action_dim=30, buffer_size=84, down_dims=(64, 128, 256), step_embed_dim=64, task="Relocate")


def make_checkpoint(
    path: str | Path,
    kind: str = "rnrdp",
    obs_dim: int = 5,
    action_dim: int = 3,
    seed: int = 0,
    task: str = "tiny",
    down_dims: tuple[int, ...] = (16, 32, 64),
    step_embed_dim: int = 16,
    **cfg_kw,
) -> str:
    """A randomly initialised checkpoint made with the core library."""
    import torch

    from rnrdp.checkpoint import Checkpoint, save_checkpoint
    from rnrdp.config import PolicyConfig
    from rnrdp.normalizer import MinMaxNormalizer
    from rnrdp.policy import build_model

    cfg_kw.setdefault("buffer_size", 8)
    cfg = PolicyConfig(
        kind=kind, obs_dim=obs_dim, action_dim=action_dim, task=task, down_dims=down_dims, step_embed_dim=step_embed_dim, **cfg_kw
    )
    g = torch.Generator().manual_seed(seed)
    model = build_model(cfg)
    with torch.no_grad():
        for p in model.parameters():  # deterministic weights, independent of torch's global RNG
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    on = MinMaxNormalizer(low=-2 * torch.ones(obs_dim), high=2 * torch.ones(obs_dim))
    an = MinMaxNormalizer(low=-3 * torch.ones(action_dim), high=3 * torch.ones(action_dim))
    weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
    save_checkpoint(path, Checkpoint(cfg, weights, on, an, {"made_by": "rnrdp_server.testing", "seed": seed}))
    return str(path)


def serve_command() -> list[str]:
    exe = Path(sys.executable).parent / "rnrdp-serve"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("rnrdp-serve")
    return [found] if found else [sys.executable, "-m", "rnrdp_server.cli"]


# The suite's servers run fp32 unless a test names a precision: --precision auto measures a
# bf16 sweep at start (seconds per server, and the suite starts about a hundred), which only
# the tests of that choice need (they pass --precision auto, or defaults=False).
# tests/conftest.py sets this; it is a list of FLAG VALUE pairs.
SUITE_DEFAULTS_ENV = "RNRDP_TEST_SERVER_DEFAULTS"


def suite_defaults(args: list[str]) -> list[str]:
    """The ``FLAG VALUE`` pairs of ``$RNRDP_TEST_SERVER_DEFAULTS`` whose flag ``args`` lacks."""
    words = os.environ.get(SUITE_DEFAULTS_ENV, "").split()
    have = {a.split("=", 1)[0] for a in args if a.startswith("--")}
    out: list[str] = []
    for flag, value in zip(words[::2], words[1::2]):
        if flag not in have:
            out += [flag, value]
    return out


class ServerProcess:
    """``rnrdp-serve ARGS`` as a subprocess; ``start()`` returns once it printed its ready line.

    ``http`` is the base URL (``None`` without HTTP).  stderr goes to ``log_path``.
    """

    def __init__(self, args: list[str], ready_timeout: float = 90.0, env: dict | None = None, defaults: bool = True):
        self.args = list(args)
        if defaults:
            self.args += suite_defaults(self.args)
        self.ready_timeout = ready_timeout
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.http: str | None = None
        self.replica: str | None = None
        self.ready_line: str | None = None
        self.stdout_tail: collections.deque[str] = collections.deque(maxlen=2000)
        self._log = tempfile.NamedTemporaryFile(prefix="rnrdp-serve-", suffix=".log", delete=False)
        self.log_path = self._log.name

    @classmethod
    def from_config(cls, cfg, extra_args: list[str] | None = None, **kw) -> "ServerProcess":
        """The server of a :class:`~rnrdp_server.config.ServerConfig` (its flags:
        :func:`rnrdp_server.cli.argv_of`), plus ``extra_args`` (e.g. ``--log-level``)."""
        from rnrdp_server.cli import argv_of

        return cls(argv_of(cfg) + list(extra_args or ()), **kw)

    def start(self) -> "ServerProcess":
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(
            serve_command() + self.args, stdout=subprocess.PIPE, stderr=self._log, text=True, env=env, start_new_session=True
        )
        line_box: list[str] = []

        def reader():
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                if line.startswith("rnrdp-serve ready"):
                    line_box.append(line.strip())
                    break
            # keep draining so the child never blocks on a full pipe (the last lines are
            # kept: uvicorn's access log goes to stdout)
            for line in self.proc.stdout:
                self.stdout_tail.append(line)

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        deadline = time.monotonic() + self.ready_timeout
        while not line_box:
            if self.proc.poll() is not None:
                raise RuntimeError(f"rnrdp-serve exited with {self.proc.returncode}:\n{self.log_tail()}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"rnrdp-serve not ready after {self.ready_timeout}s:\n{self.log_tail()}")
            time.sleep(0.02)
        self.ready_line = line_box[0]
        for tok in self.ready_line.split():
            if tok.startswith("http="):
                v = tok[5:]
                self.http = None if v == "off" else v
            elif tok.startswith("replica="):
                self.replica = tok[8:]
        return self

    def log_tail(self, n: int = 4000) -> str:
        try:
            return Path(self.log_path).read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class ActingClient:
    """One session acting every ``period_s`` on its own observations ``obs`` (``(N, C_o)``)
    in a thread, until stopped or out of observations: a control loop under load, for
    restart tests and benches.  Keeps every action, NFE count, step and replica of the
    replies, and the exception that ended it (``errors``); ``client_kw`` go to
    :class:`~rnrdp_client.PolicyClient` (e.g. ``retry_s``)."""

    def __init__(self, url: str, seed: int, obs, period_s: float = 0.03, **client_kw):
        import threading

        from rnrdp_client import PolicyClient

        self.pc = PolicyClient(url, seed=seed, **client_kw)
        self.obs, self.seed, self.period_s = obs, seed, period_s
        self.actions: list = []
        self.nfes: list[int] = []
        self.steps: list[int] = []
        self.replicas: list[str] = []
        self.times: list[float] = []  # time.monotonic() of each reply
        self.errors: list[Exception] = []
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> "ActingClient":
        self.thread.start()
        return self

    def stop(self, timeout: float = 60.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)

    @staticmethod
    def stop_all(clients: list["ActingClient"], close: bool = True) -> None:
        """Stop every loop (all signalled first, then joined), and close their clients."""
        for c in clients:
            c.stop_event.set()
        for c in clients:
            c.stop()
            if close:
                c.pc.close()

    def _run(self) -> None:
        t = 0
        while not self.stop_event.is_set() and t < len(self.obs):
            try:
                self.actions.append(self.pc.act(self.obs[t]))
            except Exception as e:  # noqa: BLE001 - kept for the caller, which wants none
                self.errors.append(e)
                return
            lt = self.pc.last_timing
            self.nfes.append(lt["nfe"])
            self.steps.append(lt["step"])
            self.replicas.append(lt["replica_id"])
            self.times.append(time.monotonic())
            t += 1
            time.sleep(self.period_s)


class Waiter:
    """An engine ``done`` callback that records ``(status, body)``; :meth:`get` waits for it."""

    def __init__(self) -> None:
        import threading

        self.ev = threading.Event()
        self.value = None

    def __call__(self, status: int, body: dict) -> None:
        self.value = (status, body)
        self.ev.set()

    def get(self, timeout: float = 30):
        assert self.ev.wait(timeout), "no reply"
        return self.value


def metric(http_base: str, name: str, **labels: str) -> float:
    """One sample of a server's ``/metrics``, e.g. ``metric(url, "rnrdp_batch_size_sum",
    model="relocate")``; 0 when the series does not exist (yet)."""
    import urllib.request

    text = urllib.request.urlopen(f"{http_base}/metrics", timeout=10).read().decode()
    want = name + ("{" + ",".join(f'{k}="{v}"' for k, v in sorted(labels.items())) + "}" if labels else "")
    for line in text.splitlines():
        if line.startswith(want + " "):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def end_child(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """End a helper process that runs until its stdin closes; killed if it does not exit."""
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)


class ZenohRouter:
    """A Zenoh router in a subprocess, listening on ``endpoint`` (multicast scouting off);
    a context manager.  ``config_file`` starts it from a JSON5 file (e.g.
    ``deploy/zenoh-tls/router.json5``), ``overrides`` then sets ``{path: value}`` in it;
    ``scheme`` ``tls`` listens with TLS (certificates from the file or the overrides)."""

    def __init__(self, port: int | None = None, config_file: str | None = None, overrides: dict | None = None,
                 scheme: str = "tcp"):
        import json

        self.port = port or free_port()
        listen = f"{scheme}/127.0.0.1:{self.port}"
        self.endpoint = f"{scheme}/localhost:{self.port}" if scheme == "tls" else listen  # TLS checks the name
        self.proc: subprocess.Popen | None = None
        over = {"mode": "router", "listen/endpoints": [listen], "scouting/multicast/enabled": False, **(overrides or {})}
        self._setup = json.dumps({"file": config_file, "over": over})

    def __enter__(self) -> "ZenohRouter":
        code = (
            "import json, sys, zenoh\n"
            "setup = json.loads(sys.argv[1])\n"
            "c = zenoh.Config.from_file(setup['file']) if setup['file'] else zenoh.Config()\n"
            "for k, v in setup['over'].items():\n"
            "    c.insert_json5(k, json.dumps(v))\n"
            "s = zenoh.open(c)\n"
            "print('up', flush=True)\n"
            "sys.stdin.read()\n"
        )
        self.proc = subprocess.Popen([sys.executable, "-c", code, self._setup], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "up":
            self.__exit__()
            raise RuntimeError("the Zenoh router did not start")
        return self

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            end_child(self.proc)


def make_test_pki(out: str | Path, certs: dict[str, str], ca_name: str = "rnrdp-test-ca") -> dict[str, tuple[str, str]]:
    """A throwaway CA in ``out`` (``ca.pem``, ``ca.key``) and, per ``{stem: common name}``,
    ``<stem>.pem`` / ``<stem>.key`` signed by it (valid for ``localhost`` and 127.0.0.1, two
    days), made with ``openssl``.  Returns ``{"ca": (pem, key), stem: (pem, key), ...}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=out)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", f"/CN={ca_name}")
    files = {"ca": (str(out / "ca.pem"), str(out / "ca.key"))}
    (out / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for stem, cn in certs.items():
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{stem}.key", "-out", f"{stem}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{stem}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", f"{stem}.pem",
            "-days", "2", "-extfile", "san.ext")
        files[stem] = (str(out / f"{stem}.pem"), str(out / f"{stem}.key"))
    return files
