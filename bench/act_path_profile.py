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
"""

from __future__ import annotations

import argparse
import collections
import shutil
import statistics
import subprocess
import sys
import tempfile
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


def main(argv=None) -> int:
    from rnrdp_client import PolicyClient
    from rnrdp_server.testing import RELOCATE_SIZED, ServerProcess, end_child, free_port, make_checkpoint
    from zenoh_minimal_lane import MinimalClient

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=2000, help="py-spy samples per second")
    ap.add_argument("--model", choices=("tiny", "relocate"), default="tiny",
                    help="tiny (the forward is small, so the rest shows) or Relocate-sized")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="rnrdp-act-profile-"))
    if args.model == "tiny":
        ckpt, dim = make_checkpoint(tmp / "m.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=8), 5
    else:
        ckpt, dim = make_checkpoint(tmp / "m.pt", "rnrdp", **RELOCATE_SIZED), 39
    obs = list(np.random.default_rng(0).uniform(-1, 1, (64, dim)).astype(np.float32))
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
