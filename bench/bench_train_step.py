"""Training-step throughput, fp32 against bf16 autocast, side by side (``rnrdp-train --precision``).

    .venv/bin/python bench/bench_train_step.py [--threads 2] [--buffer-size 84] [--batch-size 256]
        [--down-dims 64,128,256] [--reps 5] [--iters 60] [--device cpu|cuda]

Default size is the paper's Relocate RNR-DP: f = 84, C_o = 39, C_a = 30, T_o = 2, UNet
64-128-256, batch 256.  One step is what ``rnrdp-train`` does per iteration: gather a batch,
noise it at mixture levels, forward + loss (under bf16 autocast or not), backward, AdamW
step, LR step, EMA update -- with fp32 weights, optimiser and EMA in both modes.

1. **Throughput**: the two precisions alternate step by step in one process (so drifting
   machine load hits both alike); after ``--warmup`` steps each, the median of ``--reps``
   timed steps gives samples/s.  Target: bf16 / fp32 >= 1.6 at f = 84, batch 256.
2. **Loss**: from the same initial weights and the same seeded batches and noise, ``--iters``
   iterations in each precision; prints the mean training loss of the last 10 and an fp32
   evaluation loss of each final model on one fixed batch.  For scale, the same is run in
   fp32 with another data/noise seed: the bf16-vs-fp32 gap should be of that size or less.

The data are synthetic windows with structure (actions a smooth function of the
observations, per-slot drift), so the loss falls and both runs can be compared.
The last line is the whole result as JSON.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time

import torch


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--buffer-size", "-f", type=int, default=84)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--down-dims", type=lambda s: tuple(int(x) for x in s.split(",")), default=(64, 128, 256))
    ap.add_argument("--obs-dim", type=int, default=39)
    ap.add_argument("--action-dim", type=int, default=30)
    ap.add_argument("--prediction-type", choices=["epsilon", "sample", "v_prediction"], default="epsilon")
    ap.add_argument("--reps", type=int, default=5, help="timed steps per precision")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps per precision first")
    ap.add_argument("--iters", type=int, default=60, help="iterations of the loss comparison (0 = skip it)")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args(argv)


def synthetic_windows(n: int, cfg, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``obs (n, T_o, C_o)``, ``actions (n, f, C_a)`` in [-1, 1]: each action a fixed random
    smooth function of the newest observation, drifting along the slots."""
    g = torch.Generator().manual_seed(seed)
    obs = (torch.randn(n, cfg.obs_horizon, cfg.obs_dim, generator=g) * 0.5).clamp(-1, 1)
    w = torch.randn(cfg.obs_dim, cfg.action_dim, generator=g) / cfg.obs_dim**0.5
    drift = torch.randn(cfg.obs_dim, cfg.action_dim, generator=g) / cfg.obs_dim**0.5
    s = torch.linspace(0, 1, cfg.buffer_size)[None, :, None]
    last = obs[:, -1]
    actions = torch.tanh((last @ w)[:, None] + s * torch.sin(3 * last @ drift)[:, None])
    return obs, actions


class Trainer:
    """One model + AdamW + cosine LR + EMA, stepped exactly as rnrdp.train.loop does."""

    def __init__(self, cfg, tcfg, init_state, dev, precision: str, data, seed: int):
        from rnrdp.policy import build_model
        from rnrdp.schedule import make_schedule
        from rnrdp.train.ema import EMA
        from rnrdp.train.loop import lr_factor

        self.cfg, self.tcfg, self.dev, self.precision = cfg, tcfg, dev, precision
        self.model = build_model(cfg).to(dev)
        self.model.load_state_dict(init_state)
        self.model.train()
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=tcfg.lr, betas=tcfg.betas, weight_decay=tcfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: lr_factor(s, tcfg.warmup_steps, tcfg.iters))
        self.ema = EMA(self.model, tcfg.ema_power, tcfg.ema_max_decay)
        self.schedule = make_schedule(cfg.num_train_steps).to(dev)
        self.obs, self.actions = data
        self.gen = torch.Generator().manual_seed(seed)

    def step(self) -> float:
        from rnrdp.train.loop import diffusion_loss

        idx = torch.randint(0, self.obs.shape[0], (self.tcfg.batch_size,), generator=self.gen)
        obs, actions = self.obs[idx].to(self.dev), self.actions[idx].to(self.dev)
        loss = diffusion_loss(self.model, self.cfg, self.tcfg, self.schedule, obs, actions, self.gen, self.precision)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.ema.update(self.model)
        v = float(loss.detach())  # syncs a GPU, so the step is really done when timed
        return v


def eval_loss(trainer: Trainer, data, seed: int) -> float:
    """fp32 loss of the trained (non-EMA) weights on one fixed batch with fixed levels and noise."""
    from rnrdp.train.loop import diffusion_loss

    obs, actions = data
    gen = torch.Generator().manual_seed(seed)
    trainer.model.eval()
    with torch.no_grad():
        loss = diffusion_loss(
            trainer.model, trainer.cfg, trainer.tcfg, trainer.schedule, obs.to(trainer.dev), actions.to(trainer.dev), gen
        )
    trainer.model.train()
    return float(loss)


def main(argv=None) -> dict:
    from rnrdp.config import PolicyConfig, TrainConfig
    from rnrdp.policy import build_model
    from rnrdp.train.device import cpu_bf16_flags

    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    cfg = PolicyConfig.for_task(
        "Relocate", "rnrdp", obs_dim=args.obs_dim, action_dim=args.action_dim, buffer_size=args.buffer_size,
        down_dims=args.down_dims, prediction_type=args.prediction_type,
    )
    tcfg = TrainConfig(iters=max(1, args.iters), batch_size=args.batch_size, lr=args.lr, warmup_steps=min(10, args.iters))
    torch.manual_seed(args.seed)
    init = copy.deepcopy(build_model(cfg).state_dict())
    data = synthetic_windows(4096, cfg, args.seed)
    held = synthetic_windows(512, cfg, args.seed + 999)
    unit = f"{args.threads} threads" if dev.type == "cpu" else torch.cuda.get_device_name(dev)
    flags = cpu_bf16_flags() if dev.type == "cpu" else []
    print(f"train step, f={cfg.buffer_size}, C_o={cfg.obs_dim}, C_a={cfg.action_dim}, UNet "
          f"{'-'.join(map(str, cfg.down_dims))}, batch {args.batch_size}, {args.device} ({unit}"
          f"{', ' + ', '.join(flags) if flags else ''}), {cfg.prediction_type} prediction")

    # 1. throughput, interleaved
    precs = ("fp32", "bf16")
    tr = {p: Trainer(cfg, tcfg, init, dev, p, data, args.seed) for p in precs}
    times: dict[str, list[float]] = {p: [] for p in precs}
    for i in range(args.warmup + args.reps):
        for p in precs if i % 2 == 0 else precs[::-1]:  # alternate who goes first
            t0 = time.perf_counter()
            tr[p].step()
            dt = time.perf_counter() - t0
            if i >= args.warmup:
                times[p].append(dt)
    med = {p: statistics.median(times[p]) for p in precs}
    sps = {p: args.batch_size / med[p] for p in precs}
    ratio = sps["bf16"] / sps["fp32"]
    print(f"throughput: median of {args.reps} interleaved steps after {args.warmup} warm-up each")
    for p in precs:
        print(f"  {p}  {med[p] * 1e3:8.1f} ms/step  {sps[p]:8.1f} samples/s")
    print(f"  ratio bf16 / fp32  {ratio:.2f}x   (target >= 1.6 at f=84, batch 256)")
    result = {
        "config": {"buffer_size": cfg.buffer_size, "batch_size": args.batch_size, "down_dims": list(cfg.down_dims),
                   "obs_dim": cfg.obs_dim, "action_dim": cfg.action_dim, "threads": args.threads, "device": args.device,
                   "cpu_bf16_flags": flags, "reps": args.reps, "iters": args.iters},
        "ms_per_step": {p: med[p] * 1e3 for p in precs},
        "samples_per_s": sps,
        "ratio": ratio,
    }

    # 2. loss after N fixed-seed iterations from the same init
    if args.iters > 0:
        runs = {"fp32": ("fp32", args.seed), "bf16": ("bf16", args.seed), "fp32 (other seed)": ("fp32", args.seed + 1)}
        loss = {}
        for name, (p, seed) in runs.items():
            t = Trainer(cfg, tcfg, init, dev, p, data, seed)
            hist = [t.step() for _ in range(args.iters)]
            loss[name] = {"train_last10": statistics.fmean(hist[-10:]), "first": hist[0], "eval": eval_loss(t, held, 123)}
        print(f"loss after {args.iters} iterations from the same init (lr {args.lr}, same seeded batches and noise):")
        for name, v in loss.items():
            print(f"  {name:18s} first {v['first']:.4f}  last-10 train mean {v['train_last10']:.4f}  eval {v['eval']:.4f}")
        gap = abs(loss["bf16"]["eval"] - loss["fp32"]["eval"])
        noise = abs(loss["fp32 (other seed)"]["eval"] - loss["fp32"]["eval"])
        print(f"  |bf16 - fp32| eval {gap:.1e}  vs  fp32 seed-to-seed {noise:.1e}")
        result["loss"] = loss
        result["eval_gap_bf16_fp32"] = gap
        result["eval_gap_fp32_seeds"] = noise
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
