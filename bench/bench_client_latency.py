"""Client-side latency of a Relocate-sized RNR-DP policy over HTTP and over Zenoh, side by side.

Makes a random-weight checkpoint of the paper's Relocate size (f = 84, obs 39, act 30,
UNet down dims 64-128-256) in a temp dir, starts one ``rnrdp-serve`` with both transports
on free loopback ports, runs ``rnrdp-client --env Relocate`` against each, and prints p50,
p99 and the deadline-miss rate at Adroit's 100 Hz for each transport.

    .venv/bin/python bench/bench_client_latency.py                 # 2 episodes x 400 steps each
    .venv/bin/python bench/bench_client_latency.py --episodes 1 --max-steps 200 --realtime
    .venv/bin/python bench/bench_client_latency.py --kind dp        # Diffusion Policy instead

Random weights do not change the cost of a forward, so latency is what a trained model
would see; success rates are meaningless here and not printed.  This process never
imports torch: the checkpoint is made in a child process.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rnrdp_server.testing import free_port

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

_MAKE_CKPT = r"""
import sys, torch
from rnrdp.checkpoint import Checkpoint, save_checkpoint
from rnrdp.config import PolicyConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
kind, path = sys.argv[1], sys.argv[2]
cfg = PolicyConfig.for_task("Relocate", kind, down_dims=(64, 128, 256))  # f = 84, obs 39, act 30
assert (cfg.obs_dim, cfg.action_dim, cfg.buffer_size) == (39, 30, 84), cfg
torch.manual_seed(0)
m = build_model(cfg)
o, a = torch.ones(cfg.obs_dim), torch.ones(cfg.action_dim)
save_checkpoint(path, Checkpoint(cfg, m.state_dict(), MinMaxNormalizer(-o, o), MinMaxNormalizer(-a, a),
                                 {"note": "random weights, bench_client_latency"}))
print(sum(p.numel() for p in m.parameters()))
"""



def _exe(name: str) -> str:
    p = BIN / name
    return str(p) if p.exists() else name


def _wait_ready(proc: subprocess.Popen, http: str, zenoh: str, log: Path, wait_s: float = 120.0) -> None:
    import httpx
    from rnrdp_client import list_models

    t0 = time.monotonic()
    for probe in (lambda: httpx.get(f"{http}/models", timeout=1.0).status_code == 200, lambda: bool(list_models(zenoh))):
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"rnrdp-serve exited ({proc.returncode}):\n{log.read_text()[-3000:]}")
            try:
                if probe():
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            if time.monotonic() - t0 > wait_s:
                raise SystemExit(f"rnrdp-serve not ready after {wait_s:g} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.25)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=400, help="steps per episode (Relocate's full length: 400)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kind", choices=("rnrdp", "dp"), default="rnrdp")
    ap.add_argument("--realtime", action="store_true", help="real-time mode at 100 Hz instead of lock-step")
    ap.add_argument("--sessions", type=int, default=1)
    ap.add_argument("--threads", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                    help="torch threads of the server (default: half the cores, so the client and the sim keep "
                    "the rest; on 2 cores, 2 threads contend with them and double the forward time)")
    ap.add_argument("--wait", choices=("auto", "spin", "block", "both"), default="both",
                    help="the client's reply wait: auto, spin, block, or both auto and block side by side (default)")
    ap.add_argument("--keep", default=None, help="keep the reports and plots in this folder")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="rnrdp-bench-") as tmp:
        tmp_p = Path(tmp)
        out_root = Path(args.keep) if args.keep else tmp_p / "runs"
        ckpt = tmp_p / f"relocate_{args.kind}.pt"
        r = subprocess.run([sys.executable, "-c", _MAKE_CKPT, args.kind, str(ckpt)], capture_output=True, text=True,
                           cwd=ROOT)
        if r.returncode:
            raise SystemExit(f"making the checkpoint failed:\n{r.stderr[-3000:]}")
        n_params = int(r.stdout.strip().splitlines()[-1])

        hport, zport = free_port(), free_port()
        http, zenoh = f"http://127.0.0.1:{hport}", f"zenoh:tcp/127.0.0.1:{zport}"
        log = tmp_p / "server.log"
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
        with open(log, "w") as fh:
            proc = subprocess.Popen(
                [_exe("rnrdp-serve"), "--ckpt", f"relocate={ckpt}", "--torch-threads", str(args.threads),
                 "--http", f"127.0.0.1:{hport}",
                 "--zenoh", "--zenoh-listen", f"tcp/127.0.0.1:{zport}"],
                stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=env,
            )
        try:
            _wait_ready(proc, http, zenoh, log)
            reports = {}
            waits = ("auto", "block") if args.wait == "both" else (args.wait,)
            sides = [(tr, server, w) for w in waits for tr, server in (("http", http), ("zenoh", zenoh))]
            for tr, server, w in sides:
                name = tr if w == "auto" else f"{tr}-{w}"
                out = out_root / f"relocate-{args.kind}-{name}"
                cmd = [_exe("rnrdp-client"), "--env", "Relocate", "--server", server, "--model", "relocate",
                       "--episodes", str(args.episodes), "--seed", str(args.seed), "--max-steps", str(args.max_steps),
                       "--sessions", str(args.sessions), "--wait", w, "--out", str(out), "--no-progress"]
                if args.realtime:
                    cmd.append("--realtime")
                print(f"[bench] {name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
                rr = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
                if rr.returncode:
                    raise SystemExit(f"rnrdp-client over {name} failed ({rr.returncode}):\n{rr.stderr[-3000:]}")
                reports[name] = json.loads((out / "report.json").read_text())
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()

    mode = "real-time 100 Hz" if args.realtime else "lock-step, judged against the 10 ms deadline of 100 Hz"
    print(f"Relocate-sized {args.kind} (f=84, obs 39, act 30, UNet 64-128-256, {n_params / 1e6:.2f} M params, random "
          f"weights), {args.episodes} ep x {args.max_steps} steps, {args.sessions} session(s), server torch threads "
          f"{args.threads}, {mode}; every act counted (laddering happens in the warm-up reset, reported apart):")
    cols = ["transport (wait)", "p50 ms", "p95 ms", "p99 ms", "max ms", "miss@100Hz", "server compute p50",
            "transport p50", "transport p99", "NFE/act", "warm-up ms"]
    rows = []
    for name, rep in reports.items():
        s = rep["runs"][0]["summary"]
        lat, comp, tr = s["latency_ms"], s["compute_ms"], s["transport_ms"]
        f = lambda v, spec=".2f": "-" if v is None else format(v, spec)  # noqa: E731
        rows.append([name, f(lat["p50"]), f(lat["p95"]), f(lat["p99"]), f(lat["max"]),
                     f"{100 * s['deadline_miss_rate']:.2f}%", f(comp["p50"]), f(tr["p50"]), f(tr["p99"]),
                     f(s["nfe_per_action"], ".3g"), f((s["warmup_ms"] or {}).get("p50"), ".0f")])
    widths = [max(len(str(x)) for x in col) for col in zip(cols, *rows)]
    for line in [cols, ["-" * w for w in widths], *rows]:
        print("  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(line, widths))))
    print("transport = round trip minus the server's own time (receive to reply): what HTTP or Zenoh adds.")
    try:
        load = os.getloadavg()[0]
        print(f"load average at the end: {load:.1f} on {os.cpu_count()} cores (numbers are only as quiet as the machine)")
    except OSError:
        pass
    if args.keep:
        print(f"reports and plots: {out_root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
