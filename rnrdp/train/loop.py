"""The training loop: AdamW, warm-up + cosine LR, EMA, periodic checkpoints, resume, DDP.

Launched plainly it trains on one device; under ``torchrun --nproc-per-node N`` the same
call runs DistributedDataParallel (gloo on CPU, nccl on CUDA).  Every rank walks the same
seeded index stream and takes its own shard of each global batch; rank 0 alone keeps the
EMA and writes checkpoints.  Where it computes (device, ranks, bf16) is
:mod:`rnrdp.train.device`; checking and loading a run to continue, :mod:`rnrdp.train.resume`.
"""

from __future__ import annotations

import hashlib
import json
import math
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
from rnrdp.config import CP_TEACHERS, PolicyConfig, TrainConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.schedule import add_noise, make_schedule, prediction_target
from rnrdp.train.camera_use import run_camera_use
from rnrdp.train.device import DistInfo, init_distributed, resolve_device, resolve_precision
from rnrdp.train.diagnostics import last_episodes, run_diagnostic
from rnrdp.train.distill import consistency_loss, edm_consistency_loss
from rnrdp.train.edm_loss import edm_loss
from rnrdp.train.ema import EMA
from rnrdp.train.errors import TrainError
from rnrdp.train.forward import conditioned_forward
from rnrdp.train.levels import dp_levels, rnrdp_levels, sdp_levels
from rnrdp.train.resume import announce_resume, resume_path
from rnrdp.train.windows import EpisodeLike, build_windows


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

    A DP-EDM config (kind ``edm``) takes :func:`edm_loss` instead (``schedule`` unused).
    """
    b, L = actions.shape[:2]
    if cfg.kind == "edm":
        return edm_loss(model, cfg, tcfg, obs, actions, gen, precision, images)
    if cfg.kind == "rnrdp":
        levels = rnrdp_levels(b, L, tcfg.schedule, tcfg.p_linear, tcfg.levels_per, gen, tcfg.p_ladder,
                              tcfg.schedule_chunk)
    elif cfg.kind == "sdp":
        levels = sdp_levels(b, L, cfg.action_horizon, cfg.num_train_steps, gen)
    else:
        levels = dp_levels(b, L, cfg.num_train_steps, gen)
    levels = levels.to(actions.device)
    noise = torch.randn(actions.shape, generator=gen).to(actions.device)
    noisy = add_noise(schedule, actions, noise, levels)
    pred = conditioned_forward(model, cfg, tcfg, noisy, levels, obs, gen, precision, images)
    target = prediction_target(schedule, actions, noise, levels, cfg.prediction_type)
    decay = tcfg.slot_decay if cfg.kind == "rnrdp" else 1.0
    if tcfg.loss_weight == "uniform" and decay == 1.0:
        return F.mse_loss(pred.float(), target)
    w = torch.ones_like(levels, dtype=torch.float32)
    if tcfg.loss_weight == "min-snr":
        w = min_snr_weights(schedule, levels, cfg.prediction_type, tcfg.snr_gamma)
    if decay != 1.0:
        w = w * slot_weights(L, decay).to(w.device)
    return ((pred.float() - target) ** 2 * w.unsqueeze(-1)).mean()


def slot_weights(length: int, decay: float) -> Tensor:
    """``(L,)`` weights ``decay ** j`` normalised to mean 1, so the loss keeps its scale."""
    w = decay ** torch.arange(length, dtype=torch.float64)
    return (w / w.mean()).float()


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


def weights_digest(model: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _eval_policy(cfg: PolicyConfig, model: torch.nn.Module, obs_n, act_n, dev):
    """The served policy around a trained network (DP and SDP with DDIM-8, the cheap sampler;
    DP-EDM with Heun-8)."""
    from rnrdp.dp import DiffusionPolicy
    from rnrdp.relay import RelayPolicy

    model.eval()
    if cfg.kind == "rnrdp":
        return RelayPolicy(cfg, model, obs_n, act_n, device=dev)
    if cfg.kind == "sdp":
        from rnrdp.sdp import StreamingPolicy

        return StreamingPolicy(cfg, model, obs_n, act_n, device=dev, sampler="ddim", num_inference_steps=8)
    if cfg.kind == "edm":
        from rnrdp.edm import EDMPolicy

        return EDMPolicy(cfg, model, obs_n, act_n, device=dev, num_inference_steps=8)  # Heun-8: 15 NFEs a chunk
    if cfg.kind == "cp":
        from rnrdp.cp import ConsistencyPolicy

        return ConsistencyPolicy(cfg, model, obs_n, act_n, device=dev, num_inference_steps=1)
    return DiffusionPolicy(cfg, model, obs_n, act_n, device=dev, sampler="ddim", num_inference_steps=8)


def effective_warmup(tcfg: TrainConfig, say: Callable[[str], None]) -> int:
    """The warm-up steps the LR schedule uses: ``tcfg.warmup_steps``, or a tenth of a run too
    short to finish it (said once through ``say``), so the LR still reaches ``tcfg.lr``."""
    if tcfg.iters >= tcfg.warmup_steps:
        return tcfg.warmup_steps
    warmup = max(1, tcfg.iters // 10)
    say(
        f"rnrdp-train: warning: --iters {tcfg.iters} is shorter than --warmup-steps {tcfg.warmup_steps}: "
        f"warm-up scaled down to {warmup} step{'s' if warmup != 1 else ''} (a tenth of the run) so that the "
        f"learning rate reaches --lr {tcfg.lr:g}; pass --warmup-steps below --iters to choose it"
    )
    return warmup


@dataclass
class EpisodeSplit:
    """The episodes trained on, and those the end-of-run diagnostics measure (``what``
    describes them in the diagnostics' lines)."""

    train: list
    diag: list
    what: str
    holdout: int


def split_episodes(episodes: Sequence[EpisodeLike], holdout: int) -> EpisodeSplit:
    """Hold out the last ``holdout`` episodes for the diagnostics only; without a hold-out
    the diagnostics look at the last few training episodes."""
    if holdout and holdout >= len(episodes):
        raise TrainError(f"holdout_episodes={holdout} leaves no episodes to train on (there are {len(episodes)})")
    train_eps = list(episodes[:-holdout]) if holdout else list(episodes)
    if holdout:
        return EpisodeSplit(train_eps, list(episodes[-holdout:]),
                            f"windows of {holdout} held-out episode{'s' if holdout != 1 else ''}", holdout)
    k = last_episodes(len(train_eps))
    return EpisodeSplit(train_eps, train_eps[-k:],
                        f"windows of the last {k} training episode{'s' if k != 1 else ''}, not held out", 0)


def normalized_windows(train_eps: list, cfg: PolicyConfig, tcfg: TrainConfig,
                       normalizers: tuple[MinMaxNormalizer, MinMaxNormalizer] | None = None):
    """``(windows, obs_normalizer, action_normalizer)``: the normalisers fitted on the
    training windows (or the given ones: a distilled student keeps its teacher's), and the
    windows' flat ``obs (N, C_o)`` / ``actions (N, C_a)`` normalised once, so that a batch is
    a pure gather."""
    win = build_windows(train_eps, cfg)
    if normalizers is not None:
        obs_n, act_n = normalizers
    else:
        obs_n = MinMaxNormalizer.fit(win.obs, min_range=tcfg.norm_min_range)
        act_n = MinMaxNormalizer.fit(win.actions, min_range=tcfg.norm_min_range)
    win.obs, win.actions = obs_n.normalize(win.obs), act_n.normalize(win.actions)
    return win, obs_n, act_n


@dataclass
class TrainState:
    """What a resume restores: the network, optimiser, LR schedule, EMA (rank 0 only), the
    index stream and the noise generator, with the iteration reached, the smoothed loss and
    the training seconds spent so far."""

    model: nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    ema: EMA | None
    stream: IndexStream
    gen: torch.Generator
    iter: int = 0
    loss_avg: float | None = None
    seconds: float = 0.0

    @classmethod
    def fresh(cls, cfg: PolicyConfig, tcfg: TrainConfig, n_windows: int, dev: torch.device, info: DistInfo,
              warmup: int, init_weights: dict[str, Tensor] | None = None) -> "TrainState":
        # The global RNG seeded by train() initialises the weights: nothing may draw from it before.
        model = build_model(cfg).to(dev)
        if init_weights is not None:  # a distilled student starts as its teacher
            model.load_state_dict(init_weights)
        opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, betas=tcfg.betas, weight_decay=tcfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, warmup, tcfg.iters))
        ema = EMA(model, tcfg.ema_power, tcfg.ema_max_decay) if info.is_main else None
        stream = IndexStream(n_windows, tcfg.seed)
        gen = torch.Generator().manual_seed(tcfg.seed * 1_000 + info.rank)
        return cls(model, opt, sched, ema, stream, gen)

    def restore(self, st: dict[str, Any]) -> None:
        """Continue from the saved training state ``st`` (``load_resume``)."""
        self.model.load_state_dict(st["model"])
        self.opt.load_state_dict(st["optimizer"])
        self.sched.load_state_dict(st["lr_scheduler"])
        self.stream.load_state_dict(st["stream"])
        self.gen.set_state(st["generator"])
        if self.ema is not None:
            self.ema.load_state_dict(st["ema"])
        self.iter, self.loss_avg, self.seconds = int(st["iter"]), st["loss_avg"], float(st["seconds"])

    def to_dict(self, cfg: PolicyConfig, tcfg: TrainConfig, holdout: int) -> dict[str, Any]:
        """The ``.resume`` file's contents."""
        return {
            "config": cfg.to_json(),
            "train_config": json.dumps(asdict(tcfg)),
            "norm_min_range": tcfg.norm_min_range,
            "holdout_episodes": holdout,
            "iter": self.iter,
            "loss_avg": self.loss_avg,
            "seconds": self.seconds,
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "lr_scheduler": self.sched.state_dict(),
            "stream": self.stream.state_dict(),
            "generator": self.gen.get_state(),
            "ema": self.ema.state_dict(),
        }


@dataclass
class TrainRun:
    """One call of :func:`train`: its settings, data and state, and the steps it takes."""

    cfg: PolicyConfig
    tcfg: TrainConfig
    out: Path
    info: DistInfo
    dev: torch.device
    precision: str
    warmup: int
    split: EpisodeSplit
    win: Any
    obs_n: MinMaxNormalizer
    act_n: MinMaxNormalizer
    state: TrainState
    net: nn.Module  # state.model, or its DDP wrapper
    schedule: Any  # the diffusion noise schedule (not saved: rebuilt from cfg)
    local_batch: int
    say: Callable[[str], None]
    data_info: dict[str, Any] | None = None
    buffer_use: dict[str, Any] | None = None
    camera_use: dict[str, Any] | None = None
    teacher: nn.Module | None = None  # Consistency Policy: the frozen DP it is distilled from
    teacher_info: dict[str, Any] | None = None

    def iteration(self) -> float:
        """One optimiser step on this rank's shard of the next global batch; the batch's loss.
        Every rank takes the whole global batch from the stream (so all stay in step) and
        keeps every ``world``-th index: ``obs (B/world, T_o, C_o)``, ``actions (B/world, L, C_a)``."""
        s, tcfg = self.state, self.tcfg
        idx = s.stream.take(tcfg.batch_size)[self.info.rank :: self.info.world]
        obs, actions = self.win.gather(idx[: self.local_batch])
        images = self.win.gather_images(idx[: self.local_batch])
        if self.teacher is not None and self.cfg.cp_teacher == "edm":
            loss = edm_consistency_loss(self.net, self.teacher, self.cfg, tcfg, obs.to(self.dev), actions.to(self.dev),
                                        s.gen, self.precision)
        elif self.teacher is not None:
            loss = consistency_loss(self.net, self.teacher, self.cfg, tcfg, self.schedule, obs.to(self.dev),
                                    actions.to(self.dev), s.gen, self.precision)
        else:
            loss = diffusion_loss(self.net, self.cfg, tcfg, self.schedule, obs.to(self.dev), actions.to(self.dev),
                                  s.gen, self.precision, images)
        s.opt.zero_grad(set_to_none=True)
        loss.backward()
        s.opt.step()
        s.sched.step()
        if s.ema is not None:
            s.ema.update(s.model)
        lv = float(loss.detach())
        s.loss_avg = lv if s.loss_avg is None else 0.98 * s.loss_avg + 0.02 * lv
        s.iter += 1
        return lv

    @property
    def lr(self) -> float:
        return self.state.sched.get_last_lr()[0]

    def provenance(self) -> dict[str, Any]:
        """The checkpoint's provenance at the iteration reached."""
        return {
            **(self.data_info or {}),
            "iterations": self.state.iter,
            "final_loss": self.state.loss_avg,
            "train_config": asdict(self.tcfg),
            "warmup_steps_used": self.warmup,
            "precision": self.precision,
            "num_samples": len(self.win),
            "num_episodes": len(self.split.train),
            "holdout_episodes": self.split.holdout,
            **({"buffer_use": self.buffer_use} if self.buffer_use is not None else {}),
            **({"camera_use": self.camera_use} if self.camera_use is not None else {}),
            **({"teacher": self.teacher_info} if self.teacher_info is not None else {}),
            "world_size": self.info.world,
            "train_seconds": round(self.state.seconds, 1),
            "torch": torch.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def save(self) -> None:
        """Rank 0 writes the EMA checkpoint to ``out`` and the training state beside it."""
        if not self.info.is_main:
            return
        save_checkpoint(self.out, Checkpoint(self.cfg, dict(self.state.ema.shadow), self.obs_n, self.act_n,
                                             self.provenance()))
        atomic_torch_save(self.state.to_dict(self.cfg, self.tcfg, self.split.holdout), resume_path(self.out))

    def diagnostics(self) -> None:
        """End of run, rank 0: how much the EMA network (the one the checkpoint ships) uses
        its noisy-action buffer and, for a visual policy, its cameras."""
        if not (self.info.is_main and self.tcfg.diag_windows):
            return
        cfg, tcfg, sp = self.cfg, self.tcfg, self.split
        ema_model = build_model(cfg).to(self.dev)
        ema_model.load_state_dict(self.state.ema.shadow)
        self.buffer_use, lines = run_diagnostic(
            ema_model, cfg, sp.diag, self.obs_n, self.act_n, windows=sp.what, n=tcfg.diag_windows, seed=tcfg.seed
        )
        for line in lines:
            self.say(line)
        if cfg.is_visual:
            self.camera_use, lines = run_camera_use(
                _eval_policy(cfg, ema_model, self.obs_n, self.act_n, self.dev), sp.diag, windows=sp.what,
                n=tcfg.diag_windows, seed=tcfg.seed,
            )
            for line in lines:
                self.say(line)


def student_config(teacher: PolicyConfig) -> PolicyConfig:
    """A Consistency Policy's config from its teacher's (kind ``dp`` or ``edm``): the same
    network and windows, kind ``cp``, the teacher's formulation in ``cp_teacher``."""
    return teacher.replace(kind="cp", cp_teacher=teacher.kind)


def _teacher(cfg: PolicyConfig, teacher: Checkpoint | None, dev: torch.device) -> nn.Module | None:
    """The frozen teacher network a ``cp`` config is distilled from (None for other kinds);
    TrainError where there is none, or it is not a DP of the student's architecture."""
    if cfg.kind != "cp":
        if teacher is not None:
            raise TrainError(f"a teacher is for distilling a Consistency Policy (kind cp), not kind {cfg.kind}")
        return None
    if teacher is None:
        raise TrainError("a Consistency Policy is distilled from a trained Diffusion Policy: pass its checkpoint (--teacher)")
    tk = teacher.config.kind
    if tk not in CP_TEACHERS:
        raise TrainError(f"the teacher must be a Diffusion Policy (kind dp or edm), got kind {tk}")
    if cfg != student_config(teacher.config):
        raise TrainError("a Consistency Policy keeps its teacher's network and windows: build its config with "
                         f"rnrdp.train.loop.student_config(teacher.config) (kind cp, cp_teacher {tk!r})")
    if cfg.is_visual:
        raise TrainError("Consistency Policy distillation is for state policies (a camera teacher is not wired up)")
    net = build_model(teacher.config).to(dev)
    net.load_state_dict(teacher.weights)
    return net.eval().requires_grad_(False)


def _start(cfg: PolicyConfig, tcfg: TrainConfig, episodes: Sequence[EpisodeLike], out: Path, device: str,
           resume: bool, log: Callable[[str], None] | None, data_info: dict[str, Any] | None,
           teacher: Checkpoint | None = None) -> TrainRun:
    """Set-up: device and ranks, precision, warm-up, data, model and optimiser, and the saved
    state when resuming.  The order is part of the result (the global seed is set before the
    weights are drawn from it)."""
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
    warmup = effective_warmup(tcfg, say)
    st = announce_resume(out, cfg, tcfg, say) if resume else None

    teacher_net = _teacher(cfg, teacher, dev)
    split = split_episodes(episodes, tcfg.holdout_episodes)
    norms = (teacher.obs_normalizer, teacher.action_normalizer) if teacher_net is not None else None
    win, obs_n, act_n = normalized_windows(split.train, cfg, tcfg, norms)
    state = TrainState.fresh(cfg, tcfg, len(win), dev, info, warmup,
                             teacher.weights if teacher_net is not None else None)
    schedule = make_schedule(cfg.num_train_steps).to(dev)
    if st is not None:
        state.restore(st)

    net: nn.Module = state.model
    if info.world > 1:
        net = nn.parallel.DistributedDataParallel(state.model, device_ids=[dev.index] if dev.type == "cuda" else None)
    if tcfg.batch_size % info.world:
        raise TrainError(f"batch_size={tcfg.batch_size} must be divisible by the world size {info.world}")
    run = TrainRun(cfg, tcfg, out, info, dev, precision, warmup, split, win, obs_n, act_n, state, net, schedule,
                   tcfg.batch_size // info.world, say, data_info)
    if teacher_net is not None:
        run.teacher = teacher_net
        run.teacher_info = {"checkpoint": teacher.path, "iterations": teacher.provenance.get("iterations"),
                            "weights_sha256": weights_digest(teacher_net)}
    return run


class ProgressReport:
    """The progress bar, or (``progress=False``) a plain ``log`` line every ``log_every``
    iterations (None or 0: every ~10% of the run) and at the end."""

    def __init__(self, run: TrainRun, progress: bool, log: Callable[[str], None] | None, log_every: int | None):
        self.run, tcfg, main = run, run.tcfg, run.info.is_main
        self.bar = tqdm(total=tcfg.iters, initial=run.state.iter, disable=not (progress and main),
                        desc=f"train {run.cfg.kind}", unit="it")
        self.every = log_every or max(1, round(tcfg.iters / 10))
        self.plain = not progress and log is not None and main
        self.t_line, self.it_line = time.perf_counter(), run.state.iter

    def step(self) -> None:
        """After an iteration (``run.state.iter`` counts it)."""
        run, tcfg, it = self.run, self.run.tcfg, self.run.state.iter
        last = it == tcfg.iters
        if it % tcfg.log_every == 0 or last:
            self.bar.set_postfix(loss=f"{run.state.loss_avg:.4f}", lr=f"{run.lr:.2e}")
        self.bar.update(1)
        if self.plain and (it % self.every == 0 or last):
            now = time.perf_counter()
            rate = (it - self.it_line) / max(now - self.t_line, 1e-9)
            self.t_line, self.it_line = now, it
            run.say(f"iter {it}/{tcfg.iters} loss {run.state.loss_avg:.4f} lr {run.lr:.1e} {rate:.3g} it/s")

    def close(self) -> None:
        self.bar.close()


def _iterate(run: TrainRun, report: ProgressReport) -> list[float]:
    """Iterations up to ``tcfg.iters``, with a checkpoint every ``ckpt_every`` (the last one is
    written after the diagnostics); each iteration's loss.  Training seconds exclude the time
    spent saving."""
    s, tcfg = run.state, run.tcfg
    losses: list[float] = []
    s.model.train()
    t0 = time.perf_counter()
    while s.iter < tcfg.iters:
        losses.append(run.iteration())
        report.step()
        if tcfg.ckpt_every and s.iter % tcfg.ckpt_every == 0 and s.iter < tcfg.iters:
            s.seconds += time.perf_counter() - t0
            t0 = time.perf_counter()
            run.save()
    report.close()
    s.seconds += time.perf_counter() - t0
    return losses


def _finish(run: TrainRun) -> str:
    """The trained (non-EMA) weights' digest; under DDP each rank prints it (equal digests
    show the ranks stayed in step) before the process group closes."""
    digest = weights_digest(run.state.model)
    if run.info.world > 1:
        print(f"[rank {run.info.rank}] final weights digest: {digest}", flush=True)
        dist.barrier()
        dist.destroy_process_group()
    return digest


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
    teacher: Checkpoint | None = None,
) -> dict[str, Any]:
    """Train and write the EMA checkpoint to ``out``; returns a summary dict.

    ``log`` receives the run's few report lines (precision at the start, buffer use at the
    end) on rank 0; None silences them.  Without the progress bar (``progress=False``) it
    also gets a plain line every ``log_every`` iterations (None or 0: every ~10% of the
    run) and at the end: ``iter 500/8000 loss 0.2134 lr 4.9e-04 2.1 it/s``.

    ``teacher``: for a ``cp`` config, the trained DP checkpoint it is distilled from
    (:mod:`rnrdp.train.distill`); the student starts from its weights and keeps its
    normalisers."""
    out = Path(out)
    run = _start(cfg, tcfg, episodes, out, device, resume, log, data_info, teacher)
    losses = _iterate(run, ProgressReport(run, progress, log, log_every))
    run.diagnostics()
    run.save()
    digest = _finish(run)
    return {
        "out": str(out),
        "final_loss": run.state.loss_avg,
        "iterations": tcfg.iters,
        "seconds": run.state.seconds,
        "digest": digest,
        "losses": losses,
        "precision": run.precision,
        "buffer_use": run.buffer_use,
        "camera_use": run.camera_use,
    }
