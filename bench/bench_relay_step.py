"""Relay-step cost: ours (one forward + one vectorised DDPM step) against the authors'
release (the same forward + ``diffusers.DDPMScheduler.step`` slot by slot), side by side.

    .venv/bin/python bench/bench_relay_step.py [--reps 200] [--threads 2]

Paper's Relocate model: f = 84, C_a = 30, C_o = 39, T_o = 2, UNet 64-128-256.  Prints
medians of interleaved repetitions and their ratio (target: ours <= 0.5 x reference),
ours again with the network's frozen TorchScript graph (what ``load_policy`` and the
server run), and with its forward on each other runtime installed (``rnrdp-serve
--runtime openvino|onnxruntime``, :mod:`rnrdp.runtime`; target <= 0.2 x reference), then one relay step at batch 1, 8 and 32 (module and graph) with the peak
RSS of a process doing only that.
diffusers is a dev-only dependency: it is the oracle, not part of rnrdp.

``--sweep`` instead times one relay step (observe, forward, pop) by batch size, precision
and way of running the network, all in this process, interleaved per batch size::

    .venv/bin/python bench/bench_relay_step.py --sweep --batches 1,32,128 --threads 1
    .venv/bin/python bench/bench_relay_step.py --sweep --device cuda --batches 1,32,256,1024

Variants: ``module`` (eager PyTorch), ``graph`` (the frozen TorchScript graph the server
runs; bf16: the second graph traced under autocast, rnrdp.precision), ``openvino`` and
``onnxruntime`` (fp32, CPU; :mod:`rnrdp.runtime`) and, on CUDA,
``cudagraphs`` (the graph replayed per batch bucket, rnrdp.cuda_graphs).  Prints medians,
bf16 / fp32 ratios and the batching ceiling (B actions per step against one).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import torch

F, C_A, C_O = 84, 30, 39


def make_policy(compiled: bool = False):
    from rnrdp.config import PolicyConfig
    from rnrdp.normalizer import MinMaxNormalizer
    from rnrdp.policy import build_model
    from rnrdp.relay import RelayPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig.for_task("Relocate", "rnrdp", buffer_size=F)
    on = MinMaxNormalizer(-torch.ones(C_O), torch.ones(C_O))
    an = MinMaxNormalizer(-torch.ones(C_A), torch.ones(C_A))
    pol = RelayPolicy(cfg, build_model(cfg), on, an)
    if compiled and not pol.compile_for_inference():
        raise SystemExit("compiling the network failed")
    return pol


def _step(policy, state, obs) -> None:
    policy.observe(state, obs)
    policy.forward(state)
    policy.pop_action(state)


def reference_step(policy, scheduler, buffer, obs_cond, gen):
    """The release's relay step: forward, then one scheduler.step per slot, then shift."""
    levels = policy.levels.expand(buffer.shape[0], -1)
    eps = policy.model(buffer, levels, obs_cond)
    out = torch.empty_like(buffer)
    for j in range(F):
        out[:, j] = scheduler.step(eps[:, j], j, buffer[:, j], generator=gen).prev_sample
    tail = torch.randn(buffer.shape[0], 1, C_A, generator=gen)
    return out[:, 0], torch.cat([out[:, 1:], tail], dim=1)


def runtime_policy(runtime: str):
    """The compiled policy with its fp32 forward on ``runtime`` (rnrdp.runtime; exports cached
    in a temporary folder), or None when that runtime is not installed here."""
    import tempfile
    from pathlib import Path

    from rnrdp.runtime import RuntimeUnavailable, apply_runtime

    pol = make_policy(compiled=True)
    if runtime == "torch":
        return pol
    try:
        info = apply_runtime(pol, runtime, cache_dir=Path(tempfile.mkdtemp(prefix="rnrdp-bench-runtime-")))
    except RuntimeUnavailable as e:
        print(f"  ({runtime} left out: {e})")
        return None
    if info.runtime != runtime:
        raise SystemExit(f"{runtime}: {info.note}")
    return pol


def side_by_side(reps: int, runtimes: tuple[str, ...] = ("openvino", "onnxruntime"), block: int = 10) -> dict:
    """Ours (module, compiled graph, and each of ``runtimes``) and the release's step,
    interleaved in blocks of ``block`` steps so background load hits them alike; the median
    is over the blocks' mean step times.  Blocks, not single steps: a server runs one
    network's steps back to back, while single interleaved steps would each start with its
    weights evicted from the cache by the others' (about 1.3 ms more for an OpenVINO step)."""
    import diffusers

    pols = {"ours": make_policy(), "compiled": make_policy(compiled=True)}
    for rt in runtimes:
        pol = runtime_policy(rt)
        if pol is not None:
            pols[rt] = pol
    sched = diffusers.DDPMScheduler(
        num_train_timesteps=F, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon"
    )
    sched.set_timesteps(F)
    gen = torch.Generator().manual_seed(0)
    states = {k: p.new_state(0) for k, p in pols.items()}
    obs = torch.zeros(1, C_O)
    with torch.no_grad():
        for k, p in pols.items():
            p.act(states[k], obs)  # ladder once
        ref_buffer, obs_cond = states["ours"].buffer.clone(), states["ours"].obs.flatten(1)
        times = {k: [] for k in ("reference", *pols)}
        for i in range(reps // block + 2):
            for k, p in pols.items():
                t0 = time.perf_counter()
                for _ in range(block):
                    _step(p, states[k], obs)
                if i >= 2:
                    times[k].append((time.perf_counter() - t0) * 1e3 / block)
            t0 = time.perf_counter()
            for _ in range(block):
                _, ref_buffer = reference_step(pols["ours"], sched, ref_buffer, obs_cond, gen)
            if i >= 2:
                times["reference"].append((time.perf_counter() - t0) * 1e3 / block)
    med = {k: statistics.median(v) for k, v in times.items()}
    ref = med["reference"]
    out = {"ours_ms": med["ours"], "reference_ms": ref, "ratio": med["ours"] / ref, "compiled_ms": med["compiled"],
           "compiled_ratio": med["compiled"] / ref, "reps": len(times["reference"]) * block, "block": block}
    for rt in runtimes:
        if rt in med:
            out[f"{rt}_ms"], out[f"{rt}_ratio"] = med[rt], med[rt] / ref
    return out


def one_batch(batch: int, reps: int) -> dict:
    out = {"batch": batch}
    for tag, compiled in (("module", False), ("compiled", True)):
        policy = make_policy(compiled)
        state = policy.new_state(list(range(batch)))
        obs = torch.zeros(batch, C_O)
        times = []
        with torch.no_grad():
            policy.act(state, obs)
            for i in range(reps + 5):
                t0 = time.perf_counter()
                _step(policy, state, obs)
                if i >= 5:
                    times.append((time.perf_counter() - t0) * 1e3)
        out[f"{tag}_ms"] = statistics.median(times)
    out["median_ms"] = out["module_ms"]
    out["per_session_ms"] = out["module_ms"] / batch
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _sweep_policy(device: str, variant: str, prec: str, max_batch: int):
    from rnrdp.cuda_graphs import attach
    from rnrdp.precision import apply_precision

    if variant in ("openvino", "onnxruntime"):
        if device != "cpu" or prec != "fp32":
            return None  # CPU float32 only
        return runtime_policy(variant)
    pol = make_policy(compiled=variant != "module")
    if device != "cpu":
        from rnrdp.relay import RelayPolicy

        pol = RelayPolicy(pol.cfg, pol.model, pol.obs_normalizer, pol.action_normalizer, device=device)
        if variant != "module" and not pol.compile_for_inference():
            raise SystemExit("compiling the network failed")
    if prec == "bf16":
        apply_precision(pol, "bf16", 1, check=False)
    if variant == "cudagraphs" and not attach(pol, max_batch):  # captures every bucket up to max_batch
        raise SystemExit("CUDA graphs need a CUDA device")
    return pol


def sweep(device: str, batches: list[int], precisions: list[str], variants: list[str], budget_s: float) -> list[dict]:
    """Median relay-step times; per batch size every (variant, precision) in turn, repeated."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    pols = {(v, p): _sweep_policy(device, v, p, max(batches)) for v in variants for p in precisions}
    pols = {k: p for k, p in pols.items() if p is not None}
    rows = []
    for b in batches:
        obs = torch.zeros(b, C_O, device=device)
        states = {}
        with torch.inference_mode():
            for key, pol in pols.items():
                st = states[key] = pol.new_state(list(range(b)))
                pol.act(st, obs)  # ladder (and capture the bucket's graph)
                _step(pol, st, obs)
            sync()
            t0 = time.perf_counter()
            for key, pol in pols.items():
                _step(pol, states[key], obs)
            sync()
            one_round = time.perf_counter() - t0
            reps = max(3, min(200, int(budget_s / max(one_round, 1e-6))))
            times = {key: [] for key in pols}
            for _ in range(reps):
                for key, pol in pols.items():
                    t = time.perf_counter()
                    _step(pol, states[key], obs)
                    sync()
                    times[key].append((time.perf_counter() - t) * 1e3)
        for (v, p), ts in times.items():
            rows.append({"batch": b, "variant": v, "precision": p, "ms": statistics.median(ts), "reps": reps})
        print(f"  batch {b:5d}: " + ", ".join(f"{v} {p} {statistics.median(ts):8.2f} ms" for (v, p), ts in times.items()), flush=True)
    return rows


def print_sweep(rows: list[dict]) -> None:
    by = {(r["batch"], r["variant"], r["precision"]): r["ms"] for r in rows}
    batches = sorted({r["batch"] for r in rows})
    for v in dict.fromkeys(r["variant"] for r in rows):
        print(f"  {v}:")
        for p in dict.fromkeys(r["precision"] for r in rows):
            base = by.get((batches[0], v, p))
            line = []
            for b in batches:
                ms = by.get((b, v, p))
                if ms is not None:
                    line.append(f"B={b} {ms:.2f} ms ({b / ms * 1e3:.0f} act/s, x{(b / ms) / (batches[0] / base):.2f} vs B={batches[0]})")
            print(f"    {p}: " + "; ".join(line))
        if (batches[0], v, "bf16") in by and (batches[0], v, "fp32") in by:
            print("    bf16 / fp32: " + ", ".join(f"B={b} {by[(b, v, 'bf16')] / by[(b, v, 'fp32')]:.2f}" for b in batches))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--block", type=int, default=10, help="steps of one variant in a row (see side_by_side)")
    ap.add_argument("--child-batch", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--sweep", action="store_true", help="relay step by batch size x precision x variant (see the docstring)")
    ap.add_argument("--device", default="cpu", help="--sweep: cpu or cuda")
    ap.add_argument("--batches", default="1,8,32,128", help="--sweep: batch sizes")
    ap.add_argument("--precisions", default="fp32,bf16", help="--sweep: fp32,bf16")
    ap.add_argument("--variants", default=None, help="--sweep: module,graph[,cudagraphs][,openvino][,onnxruntime] (default: all this device has)")
    ap.add_argument("--budget-s", type=float, default=4.0, help="--sweep: seconds of repetitions per batch size, about")
    ap.add_argument("--json", default=None, help="--sweep: also write the rows to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.sweep:
        variants = (args.variants or ("module,graph,cudagraphs" if args.device.startswith("cuda")
                                     else "module,graph,openvino,onnxruntime")).split(",")
        batches = [int(x) for x in args.batches.split(",")]
        name = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU, {args.threads} thread(s)"
        print(f"relay step sweep, f={F}, C_a={C_A}, UNet 64-128-256, on {name}, torch {torch.__version__}")
        rows = sweep(args.device, batches, args.precisions.split(","), variants, args.budget_s)
        print_sweep(rows)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"device": name, "rows": rows}, fh, indent=1)
        return
    if args.child_batch:
        print(json.dumps(one_batch(args.child_batch, max(10, args.reps // max(1, args.child_batch // 4)))))
        return

    r = side_by_side(args.reps, block=args.block)
    print(f"relay step, f={F}, C_a={C_A}, UNet 64-128-256, batch 1, {args.threads} threads, {r['reps']} steps each, "
          f"interleaved in blocks of {r['block']}")
    print(f"  ours (forward + vectorised step)          median {r['ours_ms']:7.2f} ms")
    print(f"  reference (forward + diffusers per slot)  median {r['reference_ms']:7.2f} ms")
    print(f"  ratio ours / reference                    {r['ratio']:7.3f}   (target <= 0.5)")
    print(f"  ours, compiled graph                      median {r['compiled_ms']:7.2f} ms   ratio {r['compiled_ratio']:.3f}")
    for rt in ("openvino", "onnxruntime"):
        if f"{rt}_ms" in r:
            print(f"  ours, --runtime {rt:<12s}              median {r[f'{rt}_ms']:7.2f} ms   ratio {r[f'{rt}_ratio']:.3f}"
                  "   (target <= 0.2)")
    print("one relay step by batch (each in its own process, peak RSS of that process):")
    rows = []
    for b in (1, 8, 32):
        out = subprocess.run(
            [sys.executable, __file__, "--child-batch", str(b), "--reps", str(args.reps), "--threads", str(args.threads)],
            capture_output=True, text=True, check=True,
        )
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"  batch {b:3d}: module {row['module_ms']:7.2f} ms ({row['per_session_ms']:6.2f} ms/session), "
              f"compiled {row['compiled_ms']:7.2f} ms  peak RSS {row['peak_rss_mb']:6.0f} MB")
    print(json.dumps({"side_by_side": r, "by_batch": rows}))


if __name__ == "__main__":
    main()
