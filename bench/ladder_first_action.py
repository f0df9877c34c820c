"""How much a shipped RNR-DP's first action depends on the laddering's labels.

    .venv/bin/python bench/ladder_first_action.py --ckpt checkpoints/relocate-rnrdp [--episodes 32]

Resets the checkpoint's env on seeds 1000.. (state observations), ladders one session per
episode under ``--init ladder``, ``ladder-matched`` and ``noise`` (the same session seeds,
so the same noise), and prints the mean |first action - ladder's| beside the spread of
ladder's first actions across the episodes, and the same for the buffer each leaves.

Why the two labellings nearly agree: the action that is executed first entered at the tail
(level f - 1) and moved one slot down per step, so at every step it sat in slot w with w
steps left, where both labellings say w.  Only the slots ahead of it, discarded as warm-up
heads, are labelled differently, and they reach it only through the convolutions.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def first_actions(ckpt: str, obs: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from rnrdp.checkpoint import load_policy

    out = {}
    with torch.no_grad():
        for init in ("ladder", "ladder-matched", "noise"):
            p = load_policy(ckpt, compile=False, init=init)
            st = p.new_state(list(range(len(obs))))
            a, _ = p.act(st, torch.as_tensor(obs))
            out[init] = (a.numpy(), st.buffer.numpy())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--episodes", type=int, default=32)
    args = ap.parse_args(argv)
    from rnrdp.checkpoint import CheckpointError, load_checkpoint
    from rnrdp_sim.envs import make_env, resolve_env

    try:
        ck = load_checkpoint(args.ckpt)
    except CheckpointError as e:
        ap.error(str(e))
    if ck.config.kind != "rnrdp" or ck.config.is_visual:
        ap.error(f"{args.ckpt}: a state RNR-DP checkpoint is needed (kind {ck.config.kind}, obs {ck.config.obs_mode})")
    env = make_env(resolve_env(ck.config.env_id))
    obs = np.stack([env.reset(1000 + i) for i in range(args.episodes)]).astype(np.float32)
    env.close()
    got = first_actions(args.ckpt, obs)
    a0, b0 = got["ladder"]
    spread = float(np.abs(a0 - a0.mean(0)).mean())
    print(f"{args.ckpt}: {args.episodes} episodes, f = {ck.config.buffer_size}, {ck.config.prediction_type} prediction; "
          f"spread of ladder's first actions {spread:.5f}")
    for init in ("ladder-matched", "noise"):
        a, b = got[init]
        d = float(np.abs(a - a0).mean())
        print(f"  {init:>14}: |first action - ladder's| {d:.5f} ({d / spread:.3f} of the spread), "
              f"|buffer - ladder's| {float(np.abs(b - b0).mean()):.5f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
