"""Where an act's time goes on the server, per stage: py-spy samples of a real ``rnrdp-serve``
(and of ``bench/zenoh_minimal_lane.py``, the same messages and relay step with no rnrdp code)
while one closed-loop client acts, classified by the innermost frame that names a stage.

    .venv/bin/python bench/act_path_profile.py [--seconds 10] [--rate 2000] [--model tiny|relocate]

Needs ``py-spy`` (``pip install py-spy``) and the right to trace a child process (root, or
``ptrace_scope`` 0).  Prints, per side (``zenoh``, ``http``, ``min-zenoh``), the acts made,
the client's median round trip and "act - server" (round trip less the server's queue and
compute), and the server's CPU time per act in each stage in microseconds.  A sample's
stage is decided by its innermost frame in one of :data:`STAGES`' files (functions), so a
stage counts its own code and what it calls outside the project (msgpack, torch, Zenoh's
bindings); idle waits are not sampled (``--idle`` is off).

``--cprofile`` instead serves in this process and runs :mod:`cProfile` on the server's
threads only (the Zenoh callback per query; HTTP's event loop and the model worker), timed
by each thread's CPU clock, so a busy machine's preemptions are not counted.  Per stage it
prints the function calls per act (exact: what a trimmed path is judged by) and the CPU
microseconds per act (inflated by the profiler, about evenly per call), and for Zenoh the
unprofiled callback CPU per act beside the in-process step's.  Needs nothing but the
project:

    .venv/bin/python bench/act_path_profile.py --cprofile [--acts 3000] [--model tiny|relocate]
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

# (stage, path fragment, function names or None for any); the first match from the innermost
# frame outwards decides.  Ordered from the most specific.
STAGES = [
    ("forward", "rnrdp/", None),  # the policy: observe, relay step / DDPM, pop, noise
    ("forward", "torch/", None),
    ("auth", "rnrdp_server/auth.py", None),
    ("validate", "rnrdp_server/validate.py", None),
    ("decode", "rnrdp_client/wire.py", {"decode", "check_depth", "unpack_ndarray", "_unpack", "unpack"}),
    ("encode reply", "rnrdp_client/wire.py", None),
    ("metrics", "prometheus_client/", None),
    ("metrics", "rnrdp_server/metrics.py", None),
    ("reply + send", "rnrdp_server/zenoh_transport.py", {"_answer_now", "_answer"}),
    ("reply + send", "rnrdp_server/replies.py", None),
    ("transport in", "rnrdp_server/zenoh_transport.py", None),
    ("transport in", "rnrdp_server/http_", None),
    ("transport in", "uvicorn/", None),
    ("transport in", "starlette/", None),
    ("transport in", "fastapi/", None),
    ("transport in", "h11/", None),
    ("transport in", "httptools/", None),
    ("engine + batching", "rnrdp_server/", None),  # engine, worker, executor, scheduler, sessions
    ("minimal lane", "zenoh_minimal_lane.py", None),
    ("asyncio loop", "asyncio/", None),
]


def stage_of(frames: list[str]) -> str:
    """The stage of one sample: py-spy's frames are ``Class.func (pkg/file.py:line)``, root first."""
    for f in reversed(frames):
        name, _, where = f.partition(" (")
        where, func = "/" + where, name.rsplit(".", 1)[-1]
        for stage, frag, funcs in STAGES:
            if "/" + frag in where and (funcs is None or func in funcs):
                return stage
    return "other (threads, Zenoh runtime)"


def profile(pid: int, seconds: float, rate: int, out: Path) -> subprocess.Popen:
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    return subprocess.Popen([spy, "record", "--pid", str(pid), "--rate", str(rate), "--format", "raw", "--duration",
                             str(int(seconds)), "--nonblocking", "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def stages(path: Path, rate: int, acts: int) -> dict[str, float]:
    """Microseconds of server CPU per act in each stage."""
    us = collections.Counter()
    for line in path.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        us[stage_of(stack.split(";"))] += int(n)
    return {k: v / rate * 1e6 / acts for k, v in us.most_common()}


def drive(client, obs, seconds: float) -> tuple[int, float, float]:
    """Acts for ``seconds``: (count, median round trip ms, median act - server ms)."""
    t0, n, rtt, wire = time.monotonic(), 0, [], []
    while time.monotonic() - t0 < seconds:
        client.act(obs[n % len(obs)])
        t = client.last_timing
        rtt.append(t["rtt_ms"])
        wire.append(t["rtt_ms"] - t["compute_ms"] - t["queue_ms"])
        n += 1
    return n, statistics.median(rtt), statistics.median(wire)


# -- --cprofile: exact call counts on the server's own threads --------------------------------
# (stage, path fragment, function names or None for any), first match wins; a C function
# (msgpack, numpy, Zenoh's bindings) counts in its caller's stage.
CP_STAGES = [
    ("forward (observe, step, pop)", "rnrdp/", None),
    ("forward (observe, step, pop)", "torch/", None),
    ("forward (observe, step, pop)", "rnrdp_server/executor.py", None),
    ("auth", "rnrdp_server/auth.py", None),
    ("validate", "rnrdp_server/validate.py", None),
    ("validate", "rnrdp_server/engine.py", {"runner_obs"}),
    ("decode", "rnrdp_client/wire.py", {"decode", "_arrays_in", "unpack_ndarray", "check_depth", "decode_json"}),
    ("decode", "rnrdp_server/http_app.py", {"decode"}),
    ("encode", "rnrdp_client/wire.py", None),
    ("encode", "rnrdp_server/http_app.py", {"encode"}),
    ("metrics", "prometheus_client/", None),
    ("metrics", "rnrdp_server/metrics.py", None),
    ("reply body", "rnrdp_server/replies.py", None),
    ("reply body", "rnrdp_server/worker.py", {"_complete", "_act_body", "_reply"}),
    ("reply out", "rnrdp_server/zenoh_transport.py", {"_answer", "_answer_now"}),
    ("reply out", "rnrdp_server/http_app.py", {"set_result", "_resolve", "handle", "_send_reply"}),
    ("session table", "rnrdp_server/engine.py", None),
    ("session table", "rnrdp_server/sessions.py", None),
    ("session table", "rnrdp_client/protocol.py", None),
    ("hand-off / inline run", "rnrdp_server/worker.py", None),
    ("hand-off / inline run", "rnrdp_server/scheduler.py", None),
    ("transport in", "rnrdp_server/", None),  # zenoh_transport, http_app, http_body, http_conn
    ("transport in", "uvicorn/", None),
    ("transport in", "h11/", None),
    ("transport in", "httptools/", None),
    ("asyncio loop", "asyncio/", None),
]


def cp_stage(fn: tuple) -> str | None:
    """The stage of a pstats function key ``(file, line, name)``; ``None`` for a C function."""
    path, _, name = fn
    if path == "~":
        return None
    path = "/" + path.replace("\\", "/")
    for stage, frag, funcs in CP_STAGES:
        if "/" + frag in path and (funcs is None or name in funcs):
            return stage
    return "other"


def cp_stages(stats: pstats.Stats, acts: int) -> dict[str, tuple[float, float]]:
    """Stage -> (CPU microseconds per act, function calls per act)."""
    us, calls = collections.Counter(), collections.Counter()
    memo: dict = {}

    def of(fn):
        if fn not in memo:
            memo[fn] = cp_stage(fn)
        return memo[fn]

    for fn, (_, nc, tt, _, callers) in stats.stats.items():
        st = of(fn)
        if st is not None:
            us[st] += tt
            calls[st] += nc
            continue
        for caller, (_, c_nc, c_tt, _) in callers.items():
            st = of(caller) or "other"
            us[st] += c_tt
            calls[st] += c_nc
    return {k: (us[k] * 1e6 / acts, calls[k] / acts) for k, _ in us.most_common()}


def _thread_profiler():
    return cProfile.Profile(time.thread_time_ns, 1e-9)


class _Armed:
    """Profilers of the server's threads, started once ``on`` is set (after the warm-up)."""

    def __init__(self):
        self.on = False
        self.profiles: list[cProfile.Profile] = []
        self.cpu_ns: list[int] = []  # unprofiled: the Zenoh callback's CPU per query
        self.profiled = False
        self._local = threading.local()

    def wrap(self, cb):
        """A Zenoh callback profiled (``profiled``) or CPU-timed per query once armed."""
        def run(query) -> None:
            if not self.on:
                return cb(query)
            if not self.profiled:
                t = time.thread_time_ns()
                cb(query)
                self.cpu_ns.append(time.thread_time_ns() - t)
                return
            p = getattr(self._local, "p", None)
            if p is None:
                p = self._local.p = _thread_profiler()
                self.profiles.append(p)
            p.enable()
            try:
                cb(query)
            finally:
                p.disable()
        return run

    def hook(self, frame, event, arg):
        """``threading.setprofile``: a thread started after it hands over to cProfile at
        its first event once armed (HTTP's loop, the model worker)."""
        if self.on and threading.current_thread().name.startswith(("rnrdp-worker", "cprofile-http")):
            sys.setprofile(None)
            p = _thread_profiler()
            self.profiles.append(p)
            p.enable()

    def stats(self) -> pstats.Stats:
        return pstats.Stats(*self.profiles)


def _step_cpu_us(policy, obs, n: int) -> float:
    """Median CPU microseconds of one in-process relay step (observe, forward, pop)."""
    import torch

    st, out = policy.new_state(0), []
    with torch.inference_mode():
        policy.act(st, torch.from_numpy(obs[0])[None])  # laddering
        for i in range(n):
            t = time.thread_time_ns()
            policy.observe(st, torch.from_numpy(obs[i % len(obs)])[None])
            policy.forward(st)
            policy.pop_action(st)
            out.append(time.thread_time_ns() - t)
    return statistics.median(out) / 1e3


def cprofile_side(transport: str, ckpt: str, obs: list, acts: int) -> dict:
    """One transport served in this process, ``acts`` acts driven by a client thread of it."""
    import torch

    from rnrdp.checkpoint import load_policy
    from rnrdp_client import PolicyClient
    from rnrdp_server.config import ServeConfig
    from rnrdp_server.engine import Engine, ServedModel
    from rnrdp_server.testing import free_port
    from rnrdp_server.zenoh_transport import ZenohFrontend, make_config

    torch.set_num_threads(1)
    policy = load_policy(ckpt)
    armed = _Armed()
    threading.setprofile(armed.hook)
    engine = Engine([ServedModel("m", policy)], ServeConfig())
    engine.start()
    stop = lambda: None  # noqa: E731
    if transport == "zenoh":
        class Front(ZenohFrontend):
            def _session_cb(self, model, base=None):
                return armed.wrap(super()._session_cb(model, base))

        port = free_port()
        front = Front(engine, make_config(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
        front.start()
        url, stop = f"zenoh:tcp/127.0.0.1:{port}", front.stop
    else:
        import uvicorn

        from rnrdp_server.http_app import build_app
        from rnrdp_server.http_conn import head_timeout_protocol

        port = free_port()
        cfg = engine.cfg
        server = uvicorn.Server(uvicorn.Config(build_app(engine), host="127.0.0.1", port=port, lifespan="off",
                                               log_level="warning", http=head_timeout_protocol(cfg.body_timeout_s, cfg.max_body_bytes)))
        server.install_signal_handlers = lambda: None
        th = threading.Thread(target=server.run, name="cprofile-http", daemon=True)
        th.start()
        while not server.started:
            time.sleep(0.01)
        url = f"http://127.0.0.1:{port}"

        def stop():
            server.should_exit = True
            th.join(10)
    try:
        c = PolicyClient(url, model="m", seed=1)
        try:
            for i in range(200):  # laddering, warm-up
                c.act(obs[i % len(obs)])
            armed.on = transport == "zenoh"  # unprofiled first (Zenoh): the callback's CPU per act
            for i in range(acts if armed.on else 0):
                c.act(obs[i % len(obs)])
            armed.profiled = armed.on = True
            for i in range(acts):
                c.act(obs[i % len(obs)])
        finally:
            c.close()
    finally:
        armed.on = False
        threading.setprofile(None)
        stop()
        engine.stop()
    out = {"stages": cp_stages(armed.stats(), acts)}
    if armed.cpu_ns:
        out["callback_cpu_us"] = statistics.median(armed.cpu_ns) / 1e3
        out["step_cpu_us"] = _step_cpu_us(policy, obs, acts)
    return out


def cprofile_main(args, ckpt: str, obs: list) -> int:
    rows = {t: cprofile_side(t, ckpt, obs, args.acts) for t in ("zenoh", "http")}
    print(f"act path by stage under cProfile, {args.model} model, {args.acts} acts per transport "
          "(server threads' CPU clocks; us inflated by the profiler, calls exact)")
    names = list(dict.fromkeys(k for r in rows.values() for k in r["stages"]))
    print(f"  {'stage':32s}" + "".join(f"{t + ' us':>12s}{t + ' calls':>13s}" for t in rows))
    for k in names:
        print(f"  {k:32s}" + "".join(f"{r['stages'].get(k, (0, 0))[0]:12.1f}{r['stages'].get(k, (0, 0))[1]:13.1f}"
                                     for r in rows.values()))
    for label, skip in (("total", ()), ("total beyond the forward", ("forward (observe, step, pop)",))):
        print(f"  {label:32s}" + "".join(
            f"{sum(v[0] for k, v in r['stages'].items() if k not in skip):12.1f}"
            f"{sum(v[1] for k, v in r['stages'].items() if k not in skip):13.1f}" for r in rows.values()))
    z = rows["zenoh"]
    print(f"  unprofiled Zenoh callback CPU per act, median: {z['callback_cpu_us']:.1f} us; in-process step "
          f"{z['step_cpu_us']:.1f} us; the difference {z['callback_cpu_us'] - z['step_cpu_us']:.1f} us")
    return 0


def main(argv=None) -> int:
    from rnrdp_client import PolicyClient
    from rnrdp_server.testing import RELOCATE_SIZED, ServerProcess, end_child, free_port, make_checkpoint
    from zenoh_minimal_lane import MinimalClient

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=2000, help="py-spy samples per second")
    ap.add_argument("--model", choices=("tiny", "relocate"), default="tiny",
                    help="tiny (the forward is small, so the rest shows) or Relocate-sized")
    ap.add_argument("--cprofile", action="store_true", help="cProfile in this process instead of py-spy (module docstring)")
    ap.add_argument("--acts", type=int, default=3000, help="--cprofile: acts per transport")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="rnrdp-act-profile-"))
    if args.model == "tiny":
        ckpt, dim = make_checkpoint(tmp / "m.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=8), 5
    else:
        ckpt, dim = make_checkpoint(tmp / "m.pt", "rnrdp", **RELOCATE_SIZED), 39
    obs = list(np.random.default_rng(0).uniform(-1, 1, (64, dim)).astype(np.float32))
    if args.cprofile:
        return cprofile_main(args, ckpt, obs)
    zport, mport = free_port(), free_port()
    srv = ServerProcess(["--ckpt", f"m={ckpt}", "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast",
                         "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--precision", "fp32", "--torch-threads", "1",
                         "--log-level", "warning"]).start()
    lane = subprocess.Popen([sys.executable, str(HERE / "zenoh_minimal_lane.py"), str(ckpt), str(mport), "--model", "m"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    rows = {}
    try:
        if lane.stdout.readline().strip() != "ready":
            raise SystemExit("the minimal Zenoh lane failed to start")
        sides = {
            "zenoh": (srv.proc.pid, lambda: PolicyClient(f"zenoh:tcp/127.0.0.1:{zport}", model="m", seed=1)),
            "http": (srv.proc.pid, lambda: PolicyClient(srv.http, model="m", seed=2)),
            "min-zenoh": (lane.pid, lambda: MinimalClient(mport, "m", "profile", obs[0])),
        }
        for side, (pid, make) in sides.items():
            c = make()
            try:
                drive(c, obs, 1.0)  # laddering and warm-up
                _, rtt, wire = drive(c, obs, args.seconds)  # unprofiled: py-spy's sampling slows the server
                out = tmp / f"{side}.txt"
                spy = profile(pid, args.seconds, args.rate, out)
                time.sleep(0.3)  # py-spy attaches
                n, _, _ = drive(c, obs, args.seconds)
                _, err = spy.communicate(timeout=60)
                if not out.exists():
                    raise SystemExit(f"py-spy wrote nothing ({err.strip().splitlines()[-1] if err.strip() else 'no message'})")
                rows[side] = {"acts": n, "rtt_ms": rtt, "act_minus_server_ms": wire,
                              "stages_us": stages(out, args.rate, n)}
            finally:
                c.close()
    finally:
        lane.stdin.close()
        end_child(lane)
        srv.stop()
    print(f"act path by stage, {args.model} model, {args.seconds:g} s per side at {args.rate} samples/s "
          f"(server CPU per act, microseconds)")
    names = list(dict.fromkeys(k for r in rows.values() for k in r["stages_us"]))
    print(f"  {'stage':32s}" + "".join(f"{s:>12s}" for s in rows))
    for k in names:
        print(f"  {k:32s}" + "".join(f"{r['stages_us'].get(k, 0.0):12.1f}" for r in rows.values()))
    print(f"  {'total server CPU per act':32s}" + "".join(f"{sum(r['stages_us'].values()):12.1f}" for r in rows.values()))
    print(f"  {'acts (profiled)':32s}" + "".join(f"{r['acts']:12d}" for r in rows.values()))
    print("  unprofiled, the same client and server:")
    print(f"  {'round trip, median ms':32s}" + "".join(f"{r['rtt_ms']:12.3f}" for r in rows.values()))
    print(f"  {'act - server, median ms':32s}" + "".join(f"{r['act_minus_server_ms']:12.3f}" for r in rows.values()))
    base = rows["min-zenoh"]["act_minus_server_ms"]
    print("  act - server as a ratio to the minimal lane: " + ", ".join(
        f"{s} {r['act_minus_server_ms'] / base:.2f}x" for s, r in rows.items() if s != "min-zenoh") + "  (target <= 1.15)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
