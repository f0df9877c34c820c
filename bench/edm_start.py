"""DP-EDM's Heun chain, started and clipped two ways, scored against the demos' own chunks.

    .venv/bin/python bench/edm_start.py --ckpt checkpoints/relocate-edm \
        --data data/adroit/rnrdp/relocate/observed-v0 [--dp checkpoints/relocate-dp:ddim8] [--steps 80,8]

On ``-n`` windows of the demos' last episodes (the diagnostic's windows, normalised), every
chain plans a chunk ``(n, T_p, C_a)`` from the same unit noise ``z``, and the bench prints
its mean squared error to the demo chunk:

* ``algorithm-1``: EDM's Algorithm 1 as written, start ``sigma_max z``, no clipping;
* ``reference``: Consistency Policy's teacher (the RNR-DP paper's DP-EDM), start ``z``, every
  denoiser output clipped to ``[-1, 1]``; :class:`rnrdp.edm.EDMPolicy`'s default;
* one row per other start/clip pair, so each change is seen on its own;
* with ``--dp``, a Diffusion Policy checkpoint's chunk on the same windows, for scale.

Then the denoiser's own error ``E||D(a + sigma n; sigma) - a||^2`` by ``sigma``: where on the
chain the network is least accurate.  Ratios are to the reference row.  Everything runs
through :class:`rnrdp.edm.EDMPolicy` (one NFE per forward, as served).
"""

from __future__ import annotations

import argparse
import re
import sys

import torch

SIGMAS = (0.002, 0.01, 0.05, 0.1, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0)


def windows(ck, demos, n: int, seed: int):
    from rnrdp.train.diagnostics import diagnostic_windows, last_episodes

    eps = demos.episodes
    obs, act = diagnostic_windows(eps[-last_episodes(len(eps)):], ck.config, ck.obs_normalizer, ck.action_normalizer)
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(obs.shape[0], generator=g)[:n]
    return obs[idx], act[idx]


@torch.no_grad()
def plan(pol, obs) -> torch.Tensor:
    """Every row's finished chunk ``(n, T_p, C_a)`` from the observation windows ``obs (n, T_o, C_o)``
    (normalised), sessions seeded 0..n-1: the served path, one forward per NFE."""
    st = pol.new_state(list(range(obs.shape[0])))
    st.obs = obs.to(st.obs.dtype)
    st.has_obs = torch.ones_like(st.has_obs)
    while bool(pol.needs_forward(st).all()):
        pol.forward(st)
    return st.chunk


@torch.no_grad()
def denoiser_error(pol, obs, act, seed: int) -> list[tuple[float, float]]:
    from rnrdp.edm import EDMState

    g = torch.Generator().manual_seed(seed)
    st = pol.new_state(list(range(obs.shape[0])))
    st.obs = obs.to(st.obs.dtype)
    assert isinstance(st, EDMState)
    out = []
    for s in SIGMAS:
        x = act + s * torch.randn(act.shape, generator=g)
        d = pol.denoise(st, x, torch.full((obs.shape[0],), s))
        out.append((s, float(((d - act) ** 2).mean())))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/edm_start.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="a DP-EDM checkpoint (kind edm)")
    p.add_argument("--data", required=True, help="its demonstrations")
    p.add_argument("--dp", help="a DP checkpoint[:SAMPLER] scored on the same windows, for scale")
    p.add_argument("--steps", default="80,8", help="Heun step counts (default 80,8)")
    p.add_argument("-n", type=int, default=128, help="windows (default 128)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    from rnrdp.checkpoint import CheckpointError, build_policy, load_checkpoint
    from rnrdp.data import DatasetError, load_demos
    from rnrdp.edm import SIGMA_MAX

    try:
        ck, demos = load_checkpoint(args.ckpt), load_demos(args.data)
        steps = [int(s) for s in args.steps.split(",")]
    except (CheckpointError, DatasetError, ValueError) as e:
        print(f"edm_start: error: {e}", file=sys.stderr)
        return 2
    if ck.config.kind != "edm":
        print(f"edm_start: error: {args.ckpt} is a {ck.config.kind!r} checkpoint, not DP-EDM's 'edm'", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    obs, act = windows(ck, demos, args.n, args.seed)
    print(f"{obs.shape[0]} windows of {args.data}, chunk (T_p, C_a) = {tuple(act.shape[1:])}; "
          f"demo chunk variance {float(act.var()):.3g}")
    variants = {"reference": (1.0, True), "start z, no clip": (1.0, False),
                "start sigma_max z, clip": (SIGMA_MAX, True), "algorithm-1": (SIGMA_MAX, False)}
    for n in steps:
        pol = build_policy(ck, compile=False, num_inference_steps=n)
        mse = {}
        for name, (scale, clip) in variants.items():
            pol.start_scale, pol.clip_denoiser = scale, clip
            mse[name] = float(((plan(pol, obs) - act) ** 2).mean())
        for name, v in mse.items():
            print(f"  heun{n:<3d} {name:26s} chunk mse {v:.4g}  ({v / mse['reference']:.3g}x the reference)")
    if args.dp:
        path, _, smp = args.dp.partition(":")
        m = re.fullmatch(r"(ddpm|ddim)(\d*)", smp or "ddim8")
        if m is None:
            print(f"edm_start: error: --dp sampler {smp!r}: give ddpm or ddimN", file=sys.stderr)
            return 2
        kw = {"sampler": m.group(1), **({"num_inference_steps": int(m.group(2))} if m.group(2) else {})}
        dck = load_checkpoint(path)
        dobs, dact = windows(dck, demos, args.n, args.seed)
        v = float(((plan(build_policy(dck, compile=False, **kw), dobs) - dact) ** 2).mean())
        print(f"  {args.dp}: chunk mse {v:.4g} (same windows)")
    pol = build_policy(ck, compile=False)
    print("denoiser error E||D(a + sigma n; sigma) - a||^2 by sigma (where the network is least accurate):")
    for s, e in denoiser_error(pol, obs, act, args.seed):
        print(f"  sigma {s:<6g} {e:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
