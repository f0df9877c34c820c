"""Relay-step cost: ours (one forward + one vectorised DDPM step) against the authors'
release (the same forward + ``diffusers.DDPMScheduler.step`` slot by slot), side by side.

    .venv/bin/python bench/bench_relay_step.py [--reps 200] [--threads 2]

Paper's Relocate model: f = 84, C_a = 30, C_o = 39, T_o = 2, UNet 64-128-256.  Prints
medians of interleaved repetitions and their ratio (target: ours <= 0.5 x reference),
ours again with the network's frozen TorchScript graph (what ``load_policy`` and the
server run), then one relay step at batch 1, 8 and 32 (module and graph) with the peak
RSS of a process doing only that.
diffusers is a dev-only dependency: it is the oracle, not part of rnrdp.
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


def side_by_side(reps: int) -> dict:
    import diffusers

    policy, graph = make_policy(), make_policy(compiled=True)
    sched = diffusers.DDPMScheduler(
        num_train_timesteps=F, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon"
    )
    sched.set_timesteps(F)
    gen = torch.Generator().manual_seed(0)
    state, gstate = policy.new_state(0), graph.new_state(0)
    obs = torch.zeros(1, C_O)
    with torch.no_grad():
        policy.act(state, obs)  # ladder once
        graph.act(gstate, obs)
        ref_buffer, obs_cond = state.buffer.clone(), state.obs.flatten(1)
        ours_t, ref_t, graph_t = [], [], []
        for i in range(reps + 10):
            t0 = time.perf_counter()
            _step(policy, state, obs)
            t1 = time.perf_counter()
            _, ref_buffer = reference_step(policy, sched, ref_buffer, obs_cond, gen)
            t2 = time.perf_counter()
            _step(graph, gstate, obs)
            t3 = time.perf_counter()
            if i >= 10:
                ours_t.append((t1 - t0) * 1e3)
                ref_t.append((t2 - t1) * 1e3)
                graph_t.append((t3 - t2) * 1e3)
    ours, ref, comp = statistics.median(ours_t), statistics.median(ref_t), statistics.median(graph_t)
    return {"ours_ms": ours, "reference_ms": ref, "ratio": ours / ref, "compiled_ms": comp,
            "compiled_ratio": comp / ref, "reps": reps}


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child-batch", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.child_batch:
        print(json.dumps(one_batch(args.child_batch, max(10, args.reps // max(1, args.child_batch // 4)))))
        return

    r = side_by_side(args.reps)
    print(f"relay step, f={F}, C_a={C_A}, UNet 64-128-256, batch 1, {args.threads} threads, {r['reps']} interleaved reps")
    print(f"  ours (forward + vectorised step)          median {r['ours_ms']:7.2f} ms")
    print(f"  reference (forward + diffusers per slot)  median {r['reference_ms']:7.2f} ms")
    print(f"  ratio ours / reference                    {r['ratio']:7.3f}   (target <= 0.5)")
    print(f"  ours, compiled graph                      median {r['compiled_ms']:7.2f} ms   ratio {r['compiled_ratio']:.3f}")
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
