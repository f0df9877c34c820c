"""bf16 against fp32 on the shipped checkpoints: the gap between their executed actions.

    .venv/bin/python bench/bf16_check.py [checkpoints/NAME ...]

For each checkpoint, :func:`rnrdp.precision.check_actions` as ``rnrdp-serve --precision``
runs it at load (4 fixed sessions on fixed observations; RNR-DP: 8 acts after laddering,
DP with DDIM-8: one chunk) with the TorchScript graph in fp32 against the graph traced under
bf16 autocast.  Prints the largest gap in raw action units and as a fraction of its
dimension's range, beside the tolerance (rnrdp.precision.TOLERANCE).
"""

from __future__ import annotations

import argparse
import glob
import time
from pathlib import Path

import torch

from rnrdp.checkpoint import load_policy
from rnrdp.precision import TOLERANCE, bf16_net, check_actions


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="*")
    args = ap.parse_args()
    torch.set_num_threads(1)
    paths = args.paths or sorted(str(Path(p).parent) for p in glob.glob("checkpoints/*/config.json"))
    print(f"bf16 vs fp32 executed actions, tolerance {TOLERANCE:.0%} of the action range")
    for path in paths:
        t = time.perf_counter()
        pol = load_policy(path, sampler="ddim", num_inference_steps=8) if path.removesuffix(".pt").rstrip("/").endswith("-dp") else load_policy(path)
        r = check_actions(pol, pol.net, bf16_net(pol))
        print(f"  {path:40s} max {r['max_abs']:.4f} raw = {r['max_rel']:.2%} of the range (mean {r['mean_rel']:.3%}), "
              f"{r['acts']} acts x {r['sessions']} sessions  {'OK' if r['max_rel'] <= TOLERANCE else 'FAILS'}  "
              f"({time.perf_counter() - t:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
