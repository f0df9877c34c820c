"""The training loop: AdamW, warm-up + cosine LR, EMA, periodic checkpoints, resume, DDP.

Launched plainly it trains on one device; under ``torchrun --nproc-per-node N`` the same
call runs DistributedDataParallel (gloo on CPU, nccl on CUDA).  Every rank walks the same
seeded index stream and takes its own shard of each global batch; rank 0 alone keeps the
EMA and writes checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from rnrdp.checkpoint import Checkpoint, atomic_torch_save, save_checkpoint
from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.schedule import add_noise, make_schedule, prediction_target
from rnrdp.train.camera_use import run_camera_use
from rnrdp.train.diagnostics import last_episodes, run_diagnostic
from rnrdp.train.ema import EMA
from rnrdp.train.levels import dp_levels, rnrdp_levels
from rnrdp.train.windows import EpisodeLike, build_windows
from rnrdp.vision import frame_conditioning


class TrainError(ValueError):
    """A problem with what training was asked to do (rnrdp-train prints it as one line)."""


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(device: str, info: DistInfo) -> torch.device:
    """``device`` is ``cpu`` or ``cuda`` (``auto`` already resolved)."""
    if device == "cuda":
        if not torch.cuda.is_available():
            raise TrainError("--device cuda requested but CUDA is not available")
        torch.cuda.set_device(info.local_rank)
        return torch.device("cuda", info.local_rank)
    return torch.device(device)


def cpu_bf16_flags(cpuinfo: str | None = None) -> list[str]:
    """The bf16 matrix units this CPU advertises in ``/proc/cpuinfo`` (``amx_bf16``,
    ``avx512_bf16``); empty where there are none or the file cannot be read (not Linux)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return []
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags = set(line.partition(":")[2].split())
            return [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return []


def resolve_precision(precision: str, dev: torch.device, cpuinfo: str | None = None) -> tuple[str, str]:
    """``auto|fp32|bf16`` -> ``(fp32|bf16, why)``.

    auto picks bf16 where the hardware has bf16 matrix units: a CPU with AMX-BF16 or
    AVX512-BF16 (without them bf16 matmuls are converted in software and are no faster than
    fp32) and a GPU that supports bf16.  At paper size (f = 84, UNet 64-128-256, batch 256)
    bench/bench_train_step.py measures the gain; very small models (16-32-64) gain nothing.
    """
    if precision in ("fp32", "bf16"):
        return precision, "requested"
    if precision != "auto":
        raise TrainError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if dev.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ("bf16", "auto: the GPU supports bf16") if ok else ("fp32", "auto: the GPU has no bf16")
    if dev.type == "cpu":
        flags = cpu_bf16_flags(cpuinfo)
        if flags:
            return "bf16", f"auto: the CPU has {', '.join(f.upper().replace('_', '-') for f in flags)}"
        return "fp32", "auto: the CPU has no AMX-BF16 or AVX512-BF16"
    return "fp32", f"auto: no bf16 policy for device type {dev.type!r}"


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


class IndexStream:
    """Concatenated seeded permutations of ``range(n)``; identical on every rank."""

    def __init__(self, n: int, seed: int):
        self.n, self.seed = n, seed
        self.epoch, self.pos = 0, 0
        self._perm = self._make()

    def _make(self) -> Tensor:
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        return torch.randperm(self.n, generator=g)

    def take(self, k: int) -> Tensor:
        out = []
        while k > 0:
            if self.pos == self.n:
                self.epoch, self.pos = self.epoch + 1, 0
                self._perm = self._make()
            m = min(k, self.n - self.pos)
            out.append(self._perm[self.pos : self.pos + m])
            self.pos += m
            k -= m
        return torch.cat(out)

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "pos": self.pos}

    def load_state_dict(self, d: dict) -> None:
        self.epoch, self.pos = int(d["epoch"]), int(d["pos"])
        self._perm = self._make()


def diffusion_loss(
    model: nn.Module,
    cfg: PolicyConfig,
    tcfg: TrainConfig,
    schedule,
    obs: Tensor,
    actions: Tensor,
    gen: torch.Generator,
    precision: str = "fp32",
    images: dict[str, Tensor] | None = None,
) -> Tensor:
    """``obs (B, T_o, C_o)``, ``actions (B, L, C_a)``, both normalised -> scalar fp32 MSE loss.
    A visual policy also takes the windows' raw frames ``images {key: (B, T_o, H, W, C)}``,
    encoded here (random crops from ``gen`` while the model is in training mode) so the
    encoder learns through the same loss.

    ``precision="bf16"`` runs the network's forward under bf16 autocast (its matmuls and
    convolutions in bf16 from the fp32 weights; the backward follows the same casts, so the
    gradients land on the fp32 weights).  Levels, noising and the loss stay fp32.
    """
    b, L = actions.shape[:2]
    if cfg.kind == "rnrdp":
        levels = rnrdp_levels(b, L, tcfg.schedule, tcfg.p_linear, tcfg.levels_per, gen)
    else:
        levels = dp_levels(b, L, cfg.num_train_steps, gen)
    levels = levels.to(actions.device)
    noise = torch.randn(actions.shape, generator=gen).to(actions.device)
    noisy = add_noise(schedule, actions, noise, levels)
    if cfg.is_visual and tcfg.state_dropout > 0:
        blank = torch.rand(b, generator=gen) < tcfg.state_dropout  # (B,): these samples act from the camera
        obs = torch.where(blank.to(obs.device)[:, None, None], torch.zeros_like(obs), obs)
    with torch.autocast(actions.device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        if cfg.is_visual:
            obs = frame_conditioning(model.obs_encoder, obs, {k: v.to(actions.device) for k, v in images.items()}, gen)
        pred = model(noisy, levels, obs.flatten(1))
    target = prediction_target(schedule, actions, noise, levels, cfg.prediction_type)
    if tcfg.loss_weight == "uniform":
        return F.mse_loss(pred.float(), target)
    w = min_snr_weights(schedule, levels, cfg.prediction_type, tcfg.snr_gamma)
    return ((pred.float() - target) ** 2 * w.unsqueeze(-1)).mean()


def min_snr_weights(schedule, levels: Tensor, prediction_type: str, gamma: float) -> Tensor:
    """Min-SNR-gamma weights, shaped like ``levels`` ``(B, L)``.

    An x0 error at level t counts ``min(SNR_t, gamma)``; expressed on the predicted quantity
    that is ``min(SNR, gamma)`` for sample prediction, ``min(SNR, gamma) / SNR`` for epsilon
    (squared eps error = squared x0 error * SNR) and ``min(SNR, gamma) / (SNR + 1)`` for v
    (squared v error = squared x0 error * (SNR + 1)).  Normalised so that the mean weight over levels is 1, which
    keeps the loss on the uniform loss's scale (the learning rate keeps its meaning).
    """
    ab = schedule.alphas_cumprod
    snr = ab / (1 - ab)
    w = snr.clamp(max=gamma)
    if prediction_type == "epsilon":
        w = w / snr
    elif prediction_type == "v_prediction":
        w = w / (snr + 1)
    w = w / w.mean()
    return w.to(levels.device)[levels]


def file_digest(path: str | Path | None) -> str | None:
    if path is None or not Path(path).is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_digest(model: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _eval_policy(cfg: PolicyConfig, model: torch.nn.Module, obs_n, act_n, dev):
    """The served policy around a trained network (DP with DDIM-8, the cheap sampler)."""
    from rnrdp.dp import DiffusionPolicy
    from rnrdp.relay import RelayPolicy

    model.eval()
    if cfg.kind == "rnrdp":
        return RelayPolicy(cfg, model, obs_n, act_n, device=dev)
    return DiffusionPolicy(cfg, model, obs_n, act_n, device=dev, sampler="ddim", num_inference_steps=8)


def resume_path(out: Path) -> Path:
    return out.with_name(out.name + ".resume")


# Settings a resumed run must share with the saved one (the optimiser, LR schedule, EMA,
# index stream, noise levels and normalisers continue from the saved state); iters may
# grow, and ckpt_every, log_every, precision and diag_windows may change.
RESUME_FIXED = (
    "batch_size", "lr", "betas", "weight_decay", "warmup_steps", "ema_power", "ema_max_decay",
    "schedule", "p_linear", "levels_per", "seed", "norm_min_range", "holdout_episodes",
    "loss_weight", "snr_gamma", "state_dropout",
)
# rnrdp-train's flag for a setting, where it has one (for the hint of a refused resume).
SETTING_FLAGS = {
    "kind": "--policy", "env_id": "--env-id", "control_mode": "--control-mode", "obs_horizon": "--obs-horizon",
    "buffer_size": "-f", "pred_horizon": "--pred-horizon", "action_horizon": "--action-horizon",
    "prediction_type": "--prediction-type", "step_embed_dim": "--step-embed-dim", "down_dims": "--down-dims",
    "batch_size": "--batch-size", "lr": "--lr", "warmup_steps": "--warmup-steps", "schedule": "--schedule",
    "p_linear": "--p-linear", "levels_per": "--levels-per", "seed": "--seed", "norm_min_range": "--norm-min-range",
    "holdout_episodes": "--holdout-episodes", "loss_weight": "--loss-weight", "snr_gamma": "--snr-gamma",
    "state_dropout": "--state-dropout",
}


def _shown(name: str, v: Any) -> str:
    if name == "norm_min_range" and v is None:
        return "0"  # no floor, as --norm-min-range 0 asks for it
    if isinstance(v, (list, tuple)):
        return ",".join(_shown(name, x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def resume_mismatch(saved: dict[str, Any], now: dict[str, Any], where: Path) -> str | None:
    """One line naming each setting that differs between ``saved`` and ``now`` (same keys
    compared, plain JSON-like values), with the flags that restore the saved ones; None
    when they agree."""
    diff = [k for k in saved if k in now and saved[k] != now[k]]
    if not diff:
        return None
    parts = [f"{k} {_shown(k, saved[k])} (saved) vs {_shown(k, now[k])} (now)" for k in diff]
    fix = [f"{SETTING_FLAGS[k]} {_shown(k, saved[k])}" for k in diff if k in SETTING_FLAGS]
    if "full_res_skip" in diff and saved["full_res_skip"]:
        fix.append("--full-res-skip")
    hint = f"pass {' '.join(fix)} to continue it, or" if fix else "pass the saved settings to continue it, or"
    return f"--resume: settings differ from {where}: {', '.join(parts)}; {hint} train into another --out"


def load_resume(rpath: Path, cfg: PolicyConfig, tcfg: TrainConfig) -> dict[str, Any]:
    """The training state at ``rpath`` after checking that this run may continue it: the same
    policy config and optimisation settings (TrainError naming only the fields that differ)
    and an ``iters`` not below the saved iteration (TrainError: it would rewind; equal is a
    finished run, which trains no further and is saved again)."""
    if not rpath.is_file():
        raise TrainError(f"--resume: no training state at {rpath} (train without --resume first)")
    try:
        st = torch.load(rpath, map_location="cpu", weights_only=True)
        saved_cfg = json.loads(st["config"])
        it = int(st["iter"])
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file
        raise TrainError(f"--resume: {rpath} is not an rnrdp-train state ({type(e).__name__}: {e})") from None
    if "train_config" in st:
        saved_t = {k: v for k, v in json.loads(st["train_config"]).items() if k in RESUME_FIXED}
        saved_t.setdefault("loss_weight", "uniform")  # states from before the option trained uniform
        saved_t.setdefault("state_dropout", 0.0)
    else:  # files from before the full settings were saved
        saved_t = {"norm_min_range": st.get("norm_min_range"), "holdout_episodes": int(st.get("holdout_episodes", 0))}
    # Both sides as JSON would store them: the config's tuples (image keys, shapes, crop)
    # come back from the saved JSON as lists and must still compare equal.
    now = json.loads(json.dumps({**cfg.to_dict(), **asdict(tcfg)}))
    msg = resume_mismatch({**saved_cfg, **saved_t}, now, rpath)
    if msg:
        raise TrainError(msg)
    if tcfg.iters < it:
        raise TrainError(f"{rpath} is at iteration {it}, --iters {tcfg.iters} would rewind it; pass --iters > {it}")
    return st


def train(
    cfg: PolicyConfig,
    tcfg: TrainConfig,
    episodes: Sequence[EpisodeLike],
    out: str | Path,
    *,
    device: str = "auto",
    resume: bool = False,
    data_info: dict[str, Any] | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
    log_every: int | None = None,
) -> dict[str, Any]:
    """Train and write the EMA checkpoint to ``out``; returns a summary dict.

    ``log`` receives the run's few report lines (precision at the start, buffer use at the
    end) on rank 0; None silences them.  Without the progress bar (``progress=False``) it
    also gets a plain line every ``log_every`` iterations (None or 0: every ~10% of the
    run) and at the end: ``iter 500/8000 loss 0.2134 lr 4.9e-04 2.1 it/s``."""
    out = Path(out)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    info = init_distributed(device)
    if cfg.is_visual and info.world > 1:
        # the encoder runs outside the DDP-wrapped forward; not wired up or tested for DDP
        raise TrainError("visual policies train in one process (no torchrun / DDP yet)")
    dev = resolve_device(device, info)
    torch.manual_seed(tcfg.seed)
    precision, why = resolve_precision(tcfg.precision, dev)

    def say(line: str) -> None:
        if log is not None and info.is_main:
            log(line)

    say(f"rnrdp-train: precision {precision} ({why}); master weights, optimiser and EMA fp32")
    warmup = tcfg.warmup_steps
    if tcfg.iters < tcfg.warmup_steps:
        warmup = max(1, tcfg.iters // 10)
        say(
            f"rnrdp-train: warning: --iters {tcfg.iters} is shorter than --warmup-steps {tcfg.warmup_steps}: "
            f"warm-up scaled down to {warmup} step{'s' if warmup != 1 else ''} (a tenth of the run) so that the "
            f"learning rate reaches --lr {tcfg.lr:g}; pass --warmup-steps below --iters to choose it"
        )
    rpath = resume_path(out)
    st = load_resume(rpath, cfg, tcfg) if resume else None
    if st is not None:
        done = " (nothing left to train)" if int(st["iter"]) == tcfg.iters else ""
        say(f"rnrdp-train: resuming from iteration {int(st['iter'])} of {tcfg.iters} ({rpath}){done}")

    # Held-out episodes (the last ones) are only measured by the buffer-use diagnostic.
    k_out = tcfg.holdout_episodes
    if k_out and k_out >= len(episodes):
        raise TrainError(f"holdout_episodes={k_out} leaves no episodes to train on (there are {len(episodes)})")
    train_eps = list(episodes[:-k_out]) if k_out else list(episodes)
    if k_out:
        diag_eps = list(episodes[-k_out:])
        diag_what = f"windows of {k_out} held-out episode{'s' if k_out != 1 else ''}"
    else:
        k = last_episodes(len(train_eps))
        diag_eps = train_eps[-k:]
        diag_what = f"windows of the last {k} training episode{'s' if k != 1 else ''}, not held out"
    win = build_windows(train_eps, cfg)
    obs_n = MinMaxNormalizer.fit(win.obs, min_range=tcfg.norm_min_range)
    act_n = MinMaxNormalizer.fit(win.actions, min_range=tcfg.norm_min_range)
    # Normalise the flat data once; windows are then pure gathers.
    win.obs, win.actions = obs_n.normalize(win.obs), act_n.normalize(win.actions)

    model = build_model(cfg).to(dev)
    schedule = make_schedule(cfg.num_train_steps).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, betas=tcfg.betas, weight_decay=tcfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, warmup, tcfg.iters))
    ema = EMA(model, tcfg.ema_power, tcfg.ema_max_decay) if info.is_main else None
    stream = IndexStream(len(win), tcfg.seed)
    gen = torch.Generator().manual_seed(tcfg.seed * 1_000 + info.rank)
    start, loss_avg, t_spent = 0, None, 0.0
    buffer_use: dict[str, Any] | None = None
    camera_use: dict[str, Any] | None = None
    losses: list[float] = []

    if st is not None:
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["lr_scheduler"])
        stream.load_state_dict(st["stream"])
        gen.set_state(st["generator"])
        if ema is not None:
            ema.load_state_dict(st["ema"])
        start, loss_avg, t_spent = int(st["iter"]), st["loss_avg"], float(st["seconds"])

    ddp_model: nn.Module = model
    if info.world > 1:
        ddp_model = nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)

    if tcfg.batch_size % info.world:
        raise TrainError(f"batch_size={tcfg.batch_size} must be divisible by the world size {info.world}")
    local_batch = tcfg.batch_size // info.world

    def provenance(it: int) -> dict[str, Any]:
        return {
            **(data_info or {}),
            "iterations": it,
            "final_loss": loss_avg,
            "train_config": asdict(tcfg),
            "warmup_steps_used": warmup,
            "precision": precision,
            "num_samples": len(win),
            "num_episodes": len(train_eps),
            "holdout_episodes": k_out,
            **({"buffer_use": buffer_use} if buffer_use is not None else {}),
            **({"camera_use": camera_use} if camera_use is not None else {}),
            "world_size": info.world,
            "train_seconds": round(t_spent, 1),
            "torch": torch.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def save(it: int) -> None:
        if not info.is_main:
            return
        save_checkpoint(out, Checkpoint(cfg, dict(ema.shadow), obs_n, act_n, provenance(it)))
        atomic_torch_save(
            {
                "config": cfg.to_json(),
                "train_config": json.dumps(asdict(tcfg)),
                "norm_min_range": tcfg.norm_min_range,
                "holdout_episodes": k_out,
                "iter": it,
                "loss_avg": loss_avg,
                "seconds": t_spent,
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "lr_scheduler": sched.state_dict(),
                "stream": stream.state_dict(),
                "generator": gen.get_state(),
                "ema": ema.state_dict(),
            },
            rpath,
        )

    bar = tqdm(
        total=tcfg.iters, initial=start, disable=not (progress and info.is_main), desc=f"train {cfg.kind}", unit="it"
    )
    every = log_every or max(1, round(tcfg.iters / 10))
    plain = not progress and log is not None and info.is_main
    model.train()
    t0 = time.perf_counter()
    t_line, it_line = t0, start
    for it in range(start, tcfg.iters):
        idx = stream.take(tcfg.batch_size)[info.rank :: info.world]
        obs, actions = win.gather(idx[:local_batch])
        images = win.gather_images(idx[:local_batch])
        loss = diffusion_loss(ddp_model, cfg, tcfg, schedule, obs.to(dev), actions.to(dev), gen, precision, images)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if ema is not None:
            ema.update(model)
        lv = float(loss.detach())
        losses.append(lv)
        loss_avg = lv if loss_avg is None else 0.98 * loss_avg + 0.02 * lv
        if (it + 1) % tcfg.log_every == 0 or it + 1 == tcfg.iters:
            bar.set_postfix(loss=f"{loss_avg:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}")
        bar.update(1)
        if plain and ((it + 1) % every == 0 or it + 1 == tcfg.iters):
            now = time.perf_counter()
            rate = (it + 1 - it_line) / max(now - t_line, 1e-9)
            t_line, it_line = now, it + 1
            say(f"iter {it + 1}/{tcfg.iters} loss {loss_avg:.4f} lr {sched.get_last_lr()[0]:.1e} {rate:.3g} it/s")
        if tcfg.ckpt_every and (it + 1) % tcfg.ckpt_every == 0 and it + 1 < tcfg.iters:
            t_spent += time.perf_counter() - t0
            t0 = time.perf_counter()
            save(it + 1)
    bar.close()
    t_spent += time.perf_counter() - t0
    if info.is_main and tcfg.diag_windows:
        # On the EMA weights, i.e. the network the checkpoint ships.
        ema_model = build_model(cfg).to(dev)
        ema_model.load_state_dict(ema.shadow)
        buffer_use, lines = run_diagnostic(
            ema_model, cfg, diag_eps, obs_n, act_n, windows=diag_what, n=tcfg.diag_windows, seed=tcfg.seed
        )
        for line in lines:
            say(line)
        if cfg.is_visual:
            camera_use, lines = run_camera_use(
                _eval_policy(cfg, ema_model, obs_n, act_n, dev), diag_eps, windows=diag_what, n=tcfg.diag_windows,
                seed=tcfg.seed,
            )
            for line in lines:
                say(line)
    save(tcfg.iters)
    digest = weights_digest(model)
    if info.world > 1:
        print(f"[rank {info.rank}] final weights digest: {digest}", flush=True)
        dist.barrier()
        dist.destroy_process_group()
    return {
        "out": str(out),
        "final_loss": loss_avg,
        "iterations": tcfg.iters,
        "seconds": t_spent,
        "digest": digest,
        "losses": losses,
        "precision": precision,
        "buffer_use": buffer_use,
        "camera_use": camera_use,
    }
