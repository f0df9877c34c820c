"""``--runtime openvino|onnxruntime`` on the shipped checkpoints: the check's action gap and
the B = 1 act time against torch, side by side.

    .venv/bin/python bench/runtime_check.py [--threads 1] [--acts 200] [checkpoints/NAME ...]

For each checkpoint, :func:`rnrdp.runtime.apply_runtime` as ``rnrdp-serve --runtime`` runs it
at load (4 fixed sessions on fixed observations; RNR-DP: laddering then 8 acts, DP with
DDIM-8: one chunk), then one session's acts on the torch graph and on each runtime in
interleaved blocks of 10 (medians of the blocks' mean act time; DP: the mean over its
chunks, i.e. per executed action).  Exports go to a temporary folder, not next to the
checkpoints.
"""

from __future__ import annotations

import argparse
import glob
import statistics
import tempfile
import time
from pathlib import Path

import torch

from rnrdp.checkpoint import load_policy
from rnrdp.precision import _fixed_obs
from rnrdp.runtime import TOLERANCE, apply_runtime

RUNTIMES = ("openvino", "onnxruntime")


def _load(path: str):
    dp = path.removesuffix(".pt").rstrip("/").endswith("-dp")
    return load_policy(path, sampler="ddim", num_inference_steps=8) if dp else load_policy(path)


def act_times(pols: dict, acts: int, block: int = 10) -> dict[str, float]:
    """Median ms per act of one session on each policy, interleaved in blocks."""
    g = torch.Generator().manual_seed(0)
    first = next(iter(pols.values()))
    obs = [_fixed_obs(first, 1, g) for _ in range(block)]
    states = {k: p.new_state(0) for k, p in pols.items()}
    times = {k: [] for k in pols}
    with torch.inference_mode():
        for k, p in pols.items():
            p.act(states[k], obs[0])  # laddering / first chunk
        for i in range(acts // block + 1):
            for k, p in pols.items():
                t = time.perf_counter()
                for o in obs:
                    p.act(states[k], o)
                if i:
                    times[k].append((time.perf_counter() - t) * 1e3 / block)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="*")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--acts", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    paths = args.paths or sorted(str(Path(p).parent) for p in glob.glob("checkpoints/*/config.json"))
    cache = Path(tempfile.mkdtemp(prefix="rnrdp-runtime-check-"))
    print(f"runtimes vs torch on {len(paths)} checkpoints, {args.threads} thread(s); tolerance {TOLERANCE:.1%} of the "
          f"action range")
    for path in paths:
        pols = {"torch": _load(path)}
        gaps = {}
        for rt in RUNTIMES:
            p = _load(path)
            info = apply_runtime(p, rt, cache_dir=cache)
            gaps[rt] = (info.check["max_rel"], info.runtime == rt)
            if info.runtime == rt:
                pols[rt] = p
        ms = act_times(pols, args.acts)
        cells = [f"torch {ms['torch']:.2f} ms"]
        for rt in RUNTIMES:
            gap, ok = gaps[rt]
            speed = f"{ms[rt]:.2f} ms ({ms[rt] / ms['torch']:.2f}x)" if rt in ms else "not used"
            cells.append(f"{rt} {speed}, gap {gap:.1e} {'OK' if ok else 'FAILS'}")
        print(f"  {path:34s} " + "; ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
