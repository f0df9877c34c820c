"""Act latency with camera frames vs state only, same network size, over HTTP and Zenoh, side by side.

One ``rnrdp-serve`` (both transports, loopback) serves two random-weight checkpoints of the
same UNet (Door-sized: obs 39, act 28, UNet 32-64-128 + full-res skip, RNR-DP f = 24, the
shipped recipe's size): ``state`` takes the 39-vector, ``rgb`` the same vector plus one
``--size`` x ``--size`` uint8 RGB frame through the small-CNN encoder.  Acts alternate
between the four (transport, model) pairs round by round, so machine load hits all alike.

Prints per pair the median round trip, the server's own time (body received to reply
ready: decoding, validation, the frame's encoder forward and the denoiser), the request and reply bytes per act, and the ratio rgb /
state; then what the frame costs on the wire path: msgpack encode (client) + decode and
validation (server), measured on the same messages in this process, as a share of the rgb
round trip::

    .venv/bin/python bench/bench_image_act.py                  # 84 x 84, 300 acts per pair
    .venv/bin/python bench/bench_image_act.py --size 128 --acts 200 --kind dp

Random weights cost what trained ones do; the actions are meaningless.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rnrdp_client import PolicyClient, wire
from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint
from rnrdp_server.validate import check_obs, check_visual_obs

OBS, ACT = 39, 28
NET = dict(obs_dim=OBS, action_dim=ACT, buffer_size=24, down_dims=(32, 64, 128), full_res_skip=True,
           step_embed_dim=64, prediction_type="sample", task="Door")


def _median_us(fn, n: int = 300) -> float:
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e6


def _observe_us(ck_state: str, ck_rgb: str, state: np.ndarray, frame: np.ndarray, cam: str, threads: int) -> dict:
    """Median ``policy.observe`` time per model, in this process: where the frame encoder runs."""
    import torch

    from rnrdp.checkpoint import load_policy

    torch.set_num_threads(threads)
    out = {}
    with torch.inference_mode():
        for name, ck, o in (("state", ck_state, torch.from_numpy(state)[None]),
                            ("rgb", ck_rgb, {"state": torch.from_numpy(state)[None], cam: torch.from_numpy(frame)[None]})):
            pol = load_policy(ck)
            st = pol.new_state(0)
            out[name] = _median_us(lambda pol=pol, st=st, o=o: pol.observe(st, o), 200)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=84, help="frame height and width (default 84)")
    ap.add_argument("--acts", type=int, default=300, help="timed acts per (transport, model) pair")
    ap.add_argument("--kind", choices=("rnrdp", "dp"), default="rnrdp")
    ap.add_argument("--threads", type=int, default=1, help="server torch threads")
    args = ap.parse_args(argv)
    if args.acts < 10 or not 16 <= args.size <= 512:
        ap.error("--acts must be >= 10 and --size in [16, 512]")

    cam = "front_rgb"
    shape = (args.size, args.size, 3)
    crop = (args.size * 7 // 8,) * 2
    rng = np.random.default_rng(0)
    state = rng.uniform(-1, 1, OBS).astype(np.float32)
    frame = rng.integers(0, 256, shape, dtype=np.uint8)
    obs = {"state": {"state": state}, "rgb": {"state": state, cam: frame}}

    with tempfile.TemporaryDirectory(prefix="rnrdp-bench-img-") as tmp:
        ck_state = make_checkpoint(Path(tmp) / "state.pt", args.kind, **NET)
        ck_rgb = make_checkpoint(Path(tmp) / "rgb.pt", args.kind, image_keys=[cam], image_shapes=[list(shape)],
                                 image_crop=crop, **NET)
        observe_us = _observe_us(ck_state, ck_rgb, state, frame, cam, args.threads)
        zport = free_port()
        srv = ServerProcess(
            ["--ckpt", f"state={ck_state}", "--ckpt", f"rgb={ck_rgb}", "--dp-samplers", "ddim8",
             "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
             "--torch-threads", str(args.threads)],
            env=dict(os.environ, OMP_NUM_THREADS=str(args.threads)),
        ).start()
        names = {"state": "state", "rgb": "rgb"}
        if args.kind == "dp":
            names = {"state": "state-dp-ddim8", "rgb": "rgb-dp-ddim8"}
        where = {"http": srv.http, "zenoh": f"zenoh:tcp/127.0.0.1:{zport}"}
        pairs = [(tr, m) for tr in where for m in ("state", "rgb")]
        rtt = {p: [] for p in pairs}
        comp = {p: [] for p in pairs}
        try:
            clients = {(tr, m): PolicyClient(where[tr], model=names[m], seed=1) for tr, m in pairs}
            try:
                for p, pc in clients.items():  # laddering and the first calls' warm-up, untimed
                    for _ in range(5):
                        pc.act(obs[p[1]])
                for _ in range(args.acts):
                    for p, pc in clients.items():
                        t0 = time.perf_counter()
                        pc.act(obs[p[1]])
                        rtt[p].append((time.perf_counter() - t0) * 1e3)
                        comp[p].append(pc.last_timing["server_ms"])
            finally:
                for pc in clients.values():
                    pc.close()
        finally:
            rc = srv.stop()
        if rc:
            print(f"warning: server exited {rc}", file=sys.stderr)

    req = {m: len(wire.encode({"obs": obs[m]})) for m in ("state", "rgb")}
    reply = len(wire.encode({"action": np.zeros(ACT, np.float32), "session_id": "x" * 32, "model": "rgb", "step": 1,
                             "nfe": 1, "replica_id": "r" * 12, "timing": {"queue_ms": 0.1, "compute_ms": 1.0, "batch": 1}}))
    med = {p: statistics.median(v) for p, v in rtt.items()}
    cmed = {p: statistics.median(v) for p, v in comp.items()}
    print(f"{args.kind} Door-sized (obs {OBS}, act {ACT}, UNet 32-64-128 + full-res skip, f = 24), rgb = one "
          f"{args.size}x{args.size} uint8 frame (small CNN, crop {crop[0]}), {args.acts} acts per pair, "
          f"server torch threads {args.threads}:")
    cols = ["transport", "model", "rtt p50 ms", "server p50 ms", "request B", "reply B (about)", "rgb / state rtt"]
    rows = []
    for tr, m in pairs:
        ratio = f"{med[(tr, 'rgb')] / med[(tr, 'state')]:.2f}" if m == "rgb" else ""
        rows.append([tr, m, f"{med[(tr, m)]:.2f}", f"{cmed[(tr, m)]:.2f}", str(req[m]), str(reply), ratio])
    widths = [max(len(str(x)) for x in col) for col in zip(cols, *rows)]
    for line in [cols, ["-" * w for w in widths], *rows]:
        print("  ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w) for i, (c, w) in enumerate(zip(line, widths))))

    # The frame's wire-path cost, on the same messages, in this process.
    msgs = {m: {"obs": obs[m]} for m in ("state", "rgb")}
    blobs = {m: wire.encode(msgs[m]) for m in msgs}
    enc = {m: _median_us(lambda m=m: wire.encode(msgs[m])) for m in msgs}
    dec = {m: _median_us(lambda m=m: wire.decode(blobs[m])) for m in msgs}
    val_state = _median_us(lambda: check_obs(wire.decode(blobs["state"])["obs"], OBS)) - dec["state"]
    val_rgb = _median_us(lambda: check_visual_obs(wire.decode(blobs["rgb"])["obs"], OBS, {cam: (shape, np.dtype(np.uint8))})) - dec["rgb"]
    extra_us = (enc["rgb"] - enc["state"]) + (dec["rgb"] - dec["state"]) + (val_rgb - val_state)
    print(f"wire path per act (medians, this process): encode state {enc['state']:.1f} us / rgb {enc['rgb']:.1f} us; "
          f"decode {dec['state']:.1f} / {dec['rgb']:.1f} us; validate+copy {max(val_state, 0):.1f} / {max(val_rgb, 0):.1f} us")
    for tr in where:
        share = extra_us / 1e3 / med[(tr, "rgb")]
        srv_ms = cmed[(tr, "rgb")] - cmed[(tr, "state")]
        print(f"{tr}: the frame's encode + decode + validate adds {extra_us:.0f} us = {100 * share:.1f}% of the rgb "
              f"round trip ({med[(tr, 'rgb')]:.2f} ms); the server's time grows by {srv_ms:.2f} ms (mostly the "
              f"frame's encoder forward), the rest of the rtt gap ({med[(tr, 'rgb')] - med[(tr, 'state')] - srv_ms:.2f} "
              f"ms) is moving {req['rgb'] - req['state']} more bytes and scheduling")
    print(f"in process, one thread: observe (normalise + encode the frame) state {observe_us['state']:.0f} us / rgb "
          f"{observe_us['rgb']:.0f} us; the rgb model's frame encoder is {observe_us['rgb'] - observe_us['state']:.0f} us "
          f"of each act")
    try:
        print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    except OSError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
