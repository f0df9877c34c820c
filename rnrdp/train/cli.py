"""``rnrdp-train``: demonstrations to checkpoint.

    rnrdp-train --data demos.h5 --task StackCube --policy rnrdp --out stackcube.pt \\
        [--size auto|cpu|paper] [--iters N] [--batch-size B] [--device auto|cpu|cuda] [--resume] [overrides...]
        [--precision auto|fp32|bf16] [--norm-min-range 0.02] [--diag-windows 256] [--holdout-episodes K]
        [--no-progress [--log-every N]] [--debug]

--size picks the recipe every size flag left out takes: cpu (the shipped Adroit checkpoints':
UNet 32-64-128 + full-res skip, RNR-DP f = 24 with min-SNR loss, batch 64, 12000 iterations,
lr 5e-4, sample prediction) or paper (task preset f, UNet 64-128-256, batch 256, 10000 iterations, lr 1e-4,
epsilon); auto = cpu without CUDA, paper with it.  The choice is the first line printed.
Errors are one line on stderr (exit 2); --debug shows the traceback instead.
--data also takes a Minari datasets root (rnrdp-demos adroit --out DIR) holding one dataset,
or one for the task's env id; the line "rnrdp-train: data: PATH (why)" says which was picked.
--resume continues OUT.resume to a larger --iters with the same settings ("resuming from
iteration N of M"); other settings are refused naming only the fields that differ.

Prints the resolved precision at the start and a buffer-use line at the end (RNR-DP: how much
the executed action moves when the relay buffer vs the observations are swapped, with a
warning when the network ignores its buffer); both are stored in the checkpoint's provenance.
Runs unchanged under ``torchrun --nproc-per-node N`` (DistributedDataParallel).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from rnrdp.config import CP_TEACHERS, TRAIN_SIZES, ConfigError, PolicyConfig, TrainConfig, TrainSize, custom_task, get_task


class HelpFormatter(argparse.RawTextHelpFormatter):
    """Help lines as written, each ending with the option's default; options whose default
    is None or off say in their own help what happens without them."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help = action.help or ""
        d = action.default
        if "%(default)" in help or d is None or d is False or d == argparse.SUPPRESS or not action.option_strings:
            return help
        return f"{help} (default: %(default)s)" if help else "default: %(default)s"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rnrdp-train", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument(
        "--data", required=True,
        help="ManiSkill .h5 (+ .json), Minari dataset dir/.hdf5, D4RL-style .hdf5, or a Minari datasets root\n"
        "(e.g. rnrdp-demos adroit --out DIR) holding one dataset, or one for --task's env",
    )
    p.add_argument("--task", required=True, help="paper task short name (Relocate, StackCube, ...) or env id")
    p.add_argument("--env-id", help="for a task outside the paper's tables: its env id (the task name is then free)")
    p.add_argument("--policy", choices=["rnrdp", "dp", "sdp", "cp", "edm"], default="rnrdp",
                   help="RNR-DP, Diffusion Policy, Streaming Diffusion Policy (its buffer: --pred-horizon,\n"
                   "default 16, in chunks of --action-horizon, the task's T_a), Consistency Policy\n"
                   "(distilled from the DP or DP-EDM checkpoint --teacher, whose network and windows it keeps), or\n"
                   "DP-EDM (Diffusion Policy's chunks trained and sampled as in Karras et al. 2022, EDM:\n"
                   "served with Heun's sampler heunN, default heun80; --prediction-type is ignored)")
    p.add_argument("--teacher", metavar="DP_CKPT", help="--policy cp: the trained Diffusion Policy (dp or edm) to distil")
    p.add_argument("--out", required=True, help="the checkpoint to write: a folder (relocate: model.safetensors + JSON) or a .pt file (relocate.pt)")
    p.add_argument(
        "--size", choices=["auto", "cpu", "paper"], default="auto",
        help="the recipe the flags below default to (each flag given wins):\n"
        "  cpu   = UNet 32-64-128 + full-res skip, RNR-DP f = 24 with min-SNR loss, batch 64, 12000\n"
        "          iterations, lr 5e-4, sample prediction (the shipped Adroit checkpoints; ~35-70 min\n"
        "          on one CPU core for state demos)\n"
        "  paper = the paper's: task preset f, UNet 64-128-256, batch 256, 10000 iterations, lr 1e-4,\n"
        "          epsilon prediction (GPU-sized)\n"
        "  auto  = cpu without CUDA (or with --device cpu), paper with it; printed at start",
    )
    p.add_argument(
        "--iters", type=int, default=None,
        help="total training iterations, with --resume the new total (default: --size's, 12000 cpu / 10000 paper)",
    )
    p.add_argument(
        "--batch-size", type=int, default=None,
        help="global batch, split across DDP ranks (default: --size's, 64 cpu / 256 paper)",
    )
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="auto = cuda when available, else cpu")
    p.add_argument(
        "--precision", default="auto", choices=["auto", "fp32", "bf16"],
        help="compute precision of forward + loss (bf16 autocast; weights, optimiser and EMA stay fp32).\n"
        "auto = bf16 on a CPU with AMX-BF16/AVX512-BF16 or a bf16 GPU, else fp32",
    )
    p.add_argument(
        "--resume", action="store_true",
        help="continue from OUT.resume (written every --ckpt-every iterations and at the end) up to --iters",
    )
    p.add_argument("--max-episodes", type=int, default=None, help="train on the first N episodes only (default: all)")
    p.add_argument(
        "--no-progress", action="store_true",
        help="no progress bar: plain 'iter N/M loss ... lr ... it/s' lines instead, every --log-every iterations",
    )
    p.add_argument(
        "--log-every", type=int, default=0, metavar="N",
        help="with --no-progress: a log line every N iterations (0 = every ~10%% of the run)",
    )
    p.add_argument("--debug", action="store_true", help="on an error, show the traceback instead of the one-line message")
    g = p.add_argument_group("policy overrides (default: --size's recipe, then the task preset)")
    g.add_argument(
        "--buffer-size", "-f", type=int, dest="buffer_size",
        help="RNR-DP buffer capacity f (default: --size's, 56 cpu / the task preset paper)",
    )
    g.add_argument("--obs-horizon", type=int, help="T_o")
    g.add_argument("--pred-horizon", type=int, help="DP T_p; SDP's buffer length")
    g.add_argument("--action-horizon", type=int, help="DP T_a; SDP's chunk")
    g.add_argument(
        "--down-dims", type=lambda s: tuple(int(x) for x in s.split(",")),
        help="UNet channel widths (default: --size's, 32,64,128 cpu / 64,128,256 paper)",
    )
    g.add_argument("--step-embed-dim", type=int, help="noise-level embedding width (default: 64, the paper's)")
    g.add_argument(
        "--prediction-type", choices=["epsilon", "sample", "v_prediction"],
        help="what the network predicts: the noise, the clean actions, or the velocity\n"
        "v = sqrt(abar) eps - sqrt(1 - abar) x0 (the noise at low levels, the actions at high ones)\n"
        "(default: --size's, sample cpu / epsilon paper). Ignored for --policy edm, whose network's\n"
        "target is fixed by EDM's preconditioning (a note says so when the flag is given)",
    )
    g.add_argument(
        "--full-res-skip", action=argparse.BooleanOptionalAction, default=None,
        help="add the UNet's full-resolution skip (off = Diffusion Policy's exact UNet); helps small models with\n"
        "wide actions (default: --size's, on for cpu, off for paper)",
    )
    g.add_argument("--control-mode", help="override the preset's control mode")
    v = p.add_argument_group("visual policies (demos with camera streams)")
    v.add_argument(
        "--image-keys", default="all", metavar="KEYS",
        help="camera streams to condition on, comma-separated (e.g. 'front_rgb'); 'all' = every stream the\n"
        "demos have, 'none' = a state policy even when the demos have cameras",
    )
    v.add_argument(
        "--image-encoder", choices=["small", "resnet18"], default="small",
        help="per-camera backbone: small CNN (~0.1 M parameters, CPU-sized) or ResNet-18-GN (11 M: 45 MB\n"
        "per camera in fp32, too big for a 25 MB checkpoint); both end in spatial-softmax keypoints",
    )
    v.add_argument(
        "--crop", default="auto", metavar="H,W",
        help="encoder input size: random crops in training, the centre crop when serving; 'auto' = 7/8 of\n"
        "the frame (Diffusion Policy's 84 of 96), 'none' = whole frames",
    )
    t = p.add_argument_group("optimisation")
    t.add_argument("--lr", type=float, default=None, help="peak AdamW learning rate (default: --size's, 5e-4 cpu / 1e-4 paper)")
    t.add_argument(
        "--warmup-steps", type=int, default=500,
        help="linear LR warm-up iterations, then cosine decay to 0 at --iters (when --iters is shorter:\n"
        "scaled down to --iters // 10, at least 1, with a warning)",
    )
    t.add_argument(
        "--schedule", choices=["mixture", "linear", "random", "chunkwise"], default="mixture",
        help="RNR-DP per-slot noise levels: the paper's mixture of linear and random, one of them, or\n"
        "Streaming Diffusion Policy's chunk-wise levels (one per --schedule-chunk slots; the paper's appendix ablation)",
    )
    t.add_argument("--p-linear", type=float, default=0.4,
                   help="mixture: probability of the linear levels; chunkwise: of the chunk ladder")
    t.add_argument("--schedule-chunk", type=int, default=8, metavar="N",
                   help="chunkwise: slots per chunk, dividing f (default 8, SDP's T_a)")
    t.add_argument(
        "--p-ladder", type=float, default=0.0, metavar="P",
        help="RNR-DP: train this share of samples on the laddering's level patterns max(j, w), the labels\n"
        "of --init ladder-matched's warm-up steps, whose noisiest slots hold no signal (default 0; not in the paper)",
    )
    t.add_argument(
        "--levels-per", choices=["sample", "batch"], default="sample",
        help="mixture levels drawn per sample (paper Algorithm 2) or one vector per batch (the authors' release)",
    )
    t.add_argument(
        "--loss-weight", choices=["uniform", "min-snr"],
        help="per-slot loss weight by noise level: uniform MSE (the paper's) or min-SNR-gamma, which keeps\n"
        "the nearly-pure-noise slots from dominating and weights the slots about to run\n"
        "(default: --size's for RNR-DP, min-snr cpu / uniform paper; uniform for DP; --policy edm\n"
        "takes only uniform: its weight is EDM's lambda(sigma))",
    )
    t.add_argument("--snr-gamma", type=float, default=5.0, help="min-snr: the SNR cap gamma")
    t.add_argument(
        "--slot-decay", type=float, default=1.0, metavar="D",
        help="RNR-DP: weight slot j's loss D**j (mean 1), so the slots nearest execution count more;\n"
        "1 = every slot alike, the paper's (default). Not in the paper",
    )
    t.add_argument(
        "--state-dropout", type=float, default=0.0, metavar="P",
        help="visual policies: blank the state window of this share of training samples, so the network\n"
        "learns to act from its camera too (see the end-of-run camera-use line)",
    )
    t.add_argument("--seed", type=int, default=0, help="seed of the init, the index stream and the noise")
    t.add_argument("--cp-skip", type=int, default=10,
                   help="--policy cp: the teacher's DDIM jump, in levels, between the two points the student\n"
                   "must map to one clean chunk (default 10 of 100)")
    t.add_argument("--cp-edm-steps", type=int, default=18,
                   help="--policy cp from a DP-EDM teacher: levels of the Karras grid whose neighbours the\n"
                   "student must map to one clean chunk, joined by one teacher Heun step (default 18)")
    t.add_argument("--cp-dsm-weight", type=float, default=1.0,
                   help="--policy cp: weight of the plain denoising loss beside the consistency loss (default 1)")
    t.add_argument(
        "--ckpt-every", type=int, default=1000, metavar="N",
        help="write the checkpoint and OUT.resume every N iterations (0 = only at the end)",
    )
    t.add_argument(
        "--norm-min-range", type=float, default=0.02, metavar="M",
        help="floor on each obs/action dimension's normalisation range: narrower spans are widened about\n"
        "their midpoint to M, so a near-constant dimension is not amplified by 2/span (0 = no floor,\n"
        "the normaliser before this option; stored in the checkpoint)",
    )
    d = p.add_argument_group("buffer-use diagnostic (end of run; RNR-DP only)")
    d.add_argument(
        "--diag-windows", type=int, default=256, metavar="N",
        help="windows on which to measure how much the executed action depends on the buffer vs the\n"
        "observations (printed and stored in the checkpoint's provenance; 0 = skip)",
    )
    d.add_argument(
        "--holdout-episodes", type=int, default=0, metavar="K",
        help="keep the last K episodes out of training and measure on them (0: train on all,\n"
        "measure on the last 10%% of the training episodes, and say so)",
    )
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


# The flags a --size sets when they are not given, as (attribute, flag, TrainSize field).
SIZE_FLAGS = (
    ("buffer_size", "-f", "buffer_size"), ("down_dims", "--down-dims", "down_dims"),
    ("full_res_skip", "--[no-]full-res-skip", "full_res_skip"), ("prediction_type", "--prediction-type", "prediction_type"),
    ("batch_size", "--batch-size", "batch_size"), ("iters", "--iters", "iters"), ("lr", "--lr", "lr"),
)


def resolve_size(size: str, device: str, cuda_available: bool) -> tuple[TrainSize, str]:
    """``--size`` -> (the recipe, why): auto is cpu without CUDA or with --device cpu, paper with it."""
    if size != "auto":
        return TRAIN_SIZES[size], "requested"
    if device == "cpu":
        return TRAIN_SIZES["cpu"], "--device cpu"
    if device == "cuda":
        return TRAIN_SIZES["paper"], "--device cuda"
    return (TRAIN_SIZES["paper"], "CUDA available") if cuda_available else (TRAIN_SIZES["cpu"], "no CUDA")


def apply_size(args: argparse.Namespace, size: TrainSize) -> list[str]:
    """Fill every size-set flag left out with the recipe's value (f only for RNR-DP: DP keeps
    its preset T_p / T_a); returns the flags that were given, which win."""
    given = []
    for attr, flag, field in SIZE_FLAGS:
        if getattr(args, attr) is not None:
            given.append(flag)
        elif attr != "buffer_size" or args.policy == "rnrdp":
            setattr(args, attr, getattr(size, field))
    if args.loss_weight is not None:
        given.append("--loss-weight")
    else:
        args.loss_weight = size.rnrdp_loss_weight if args.policy == "rnrdp" else "uniform"
    return given


def effective_size(args: argparse.Namespace, size: TrainSize) -> TrainSize:
    """The recipe with the flags given on the command line in place of its own values (what
    the run actually uses, for the size line)."""
    used = {field: getattr(args, attr) for attr, _, field in SIZE_FLAGS if getattr(args, attr) is not None}
    if getattr(args, "loss_weight", None) is not None:
        used["rnrdp_loss_weight"] = args.loss_weight
    return dataclasses.replace(size, **used)


def size_line(size: TrainSize, why: str, kind: str, preset_f: int, given: list[str]) -> str:
    """``rnrdp-train: size cpu (no CUDA): UNet 32-64-128 + full-res skip, f = 56, ...; override
    any of them with its flag`` (and which flags were given, when some were)."""
    line = f"rnrdp-train: size {size.name} ({why}): {size.describe(kind, preset_f)}; override any of them with its flag"
    if given:
        line += f" (given here: {', '.join(given)})"
    if kind == "cp":  # the network and windows are the teacher's: the recipe's optimiser settings alone apply
        line += "; --policy cp keeps its teacher's network, windows and target (the next line)"
    return line


def image_options(args: argparse.Namespace, streams: dict[str, tuple[tuple[int, ...], str]]) -> dict:
    """PolicyConfig's image fields from --image-keys / --image-encoder / --crop and the demos'
    camera streams ``{key: ((H, W, C), dtype)}``; ``{}`` for a state policy."""
    if args.image_keys == "none" or (args.image_keys == "all" and not streams):
        return {}
    keys = list(streams) if args.image_keys == "all" else [k.strip() for k in args.image_keys.split(",") if k.strip()]
    unknown = [k for k in keys if k not in streams]
    if unknown:
        have = ", ".join(sorted(streams)) or "none"
        raise ConfigError(f"--image-keys {unknown}: the demos have no such camera stream (they have: {have})")
    shapes = [tuple(streams[k][0]) for k in keys]
    if args.crop == "none":
        crop = None
    elif args.crop == "auto":
        crop = (min(s[0] for s in shapes) * 7 // 8, min(s[1] for s in shapes) * 7 // 8)
    else:
        try:
            parts = [int(x) for x in args.crop.split(",")]
        except ValueError:
            raise ConfigError(f"--crop {args.crop!r}: expected H,W (or one number, or auto / none)") from None
        crop = (parts[0], parts[-1]) if len(parts) in (1, 2) else None
        if crop is None:
            raise ConfigError(f"--crop {args.crop!r}: expected H,W (or one number, or auto / none)")
    return dict(image_keys=keys, image_shapes=shapes, image_encoder=args.image_encoder, image_crop=crop)


def teacher_config(args: argparse.Namespace, cfg: PolicyConfig):
    """``--policy cp --teacher DP``: the student's config (the teacher's, kind ``cp``) and the
    teacher's checkpoint; ConfigError / CheckpointError naming what does not fit."""
    from rnrdp.checkpoint import load_checkpoint
    from rnrdp.train.loop import student_config

    if cfg.kind != "cp":
        raise ConfigError(f"--teacher is for --policy cp (distilling a Consistency Policy), not --policy {cfg.kind}")
    if not args.teacher:
        raise ConfigError("--policy cp distils a trained Diffusion Policy: pass --teacher DP_CHECKPOINT")
    teacher = load_checkpoint(args.teacher)
    tc = teacher.config
    if tc.kind not in CP_TEACHERS:
        raise ConfigError(f"--teacher {args.teacher} is a {tc.kind} checkpoint; a Consistency Policy needs a DP or "
                          "DP-EDM teacher")
    if (tc.obs_dim, tc.action_dim, tc.env_id) != (cfg.obs_dim, cfg.action_dim, cfg.env_id):
        raise ConfigError(f"--teacher {args.teacher} acts on {tc.env_id} (obs {tc.obs_dim}, action {tc.action_dim}); "
                          f"the demos are {cfg.env_id} (obs {cfg.obs_dim}, action {cfg.action_dim})")
    return student_config(tc), teacher


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch

    from rnrdp.checkpoint import CheckpointError
    from rnrdp.data import DatasetError, check_task, find_dataset, load_demos
    from rnrdp.train.loop import TrainError, train

    rank0 = int(os.environ.get("RANK", "0")) == 0

    def fail(e: Exception) -> int:
        if args.debug:  # the traceback, as Python prints it
            raise e
        print(f"rnrdp-train: error: {e}", file=sys.stderr)
        return 2

    try:
        if args.log_every < 0:
            raise ConfigError(f"--log-every must be >= 0, got {args.log_every}")
        task = custom_task(args.task, args.env_id) if args.env_id else get_task(args.task)
        size, size_why = resolve_size(args.size, args.device, torch.cuda.is_available())
        given = apply_size(args, size)
        if rank0:
            print(size_line(effective_size(args, size), size_why, args.policy, task.buffer_size, given), flush=True)
        if args.policy == "edm":
            if "--prediction-type" in given and rank0:
                print(f"rnrdp-train: --prediction-type {args.prediction_type} is ignored for --policy edm (EDM's "
                      "preconditioning fixes what the network learns)", flush=True)
            args.prediction_type = None  # the config keeps its default, unused by an edm network
            if args.loss_weight != "uniform":
                raise ConfigError(f"--loss-weight {args.loss_weight} does not apply to --policy edm: its loss weight is "
                                  "EDM's lambda(sigma) (use uniform)")
        data, why = find_dataset(args.data, env_id=task.env_id)
        if why and rank0:
            print(f"rnrdp-train: data: {data} ({why})", flush=True)
        demos = load_demos(data, max_episodes=args.max_episodes)
        control_mode = args.control_mode or task.control_mode
        check_task(demos, task.env_id, control_mode)
        cfg = PolicyConfig.for_task(
            task,
            args.policy,
            obs_dim=demos.obs_dim,
            action_dim=demos.act_dim,
            control_mode=control_mode,
            buffer_size=args.buffer_size,
            obs_horizon=args.obs_horizon,
            pred_horizon=args.pred_horizon,
            action_horizon=args.action_horizon,
            down_dims=args.down_dims,
            step_embed_dim=args.step_embed_dim,
            prediction_type=args.prediction_type,
            full_res_skip=args.full_res_skip,
            **image_options(args, getattr(demos, "image_keys", {}) or {}),
        )
        teacher = None
        if args.teacher or cfg.kind == "cp":
            cfg, teacher = teacher_config(args, cfg)
            if rank0:
                print(f"rnrdp-train: Consistency Policy distilled from {args.teacher} (its network and windows: "
                      f"T_p = {cfg.pred_horizon}, T_a = {cfg.action_horizon}, "
                      + (f"EDM's sigma, {args.cp_edm_steps} Karras levels)" if cfg.cp_teacher == "edm"
                         else f"{cfg.num_train_steps} levels)"), flush=True)
        if args.p_ladder and cfg.kind != "rnrdp":
            raise ConfigError(f"--p-ladder {args.p_ladder:g} applies to RNR-DP's buffer levels; DP and SDP draw one "
                              "level per chunk")
        relay_levels = [f"--{k.replace('_', '-')} {getattr(args, k)}" for k, d in
                        (("schedule", "mixture"), ("p_linear", 0.4), ("schedule_chunk", 8)) if getattr(args, k) != d]
        if relay_levels and cfg.kind != "rnrdp":
            raise ConfigError(f"{', '.join(relay_levels)} set RNR-DP's per-slot levels; {cfg.kind.upper()} draws its "
                              "own (one level per chunk)")
        if args.schedule == "chunkwise" and cfg.buffer_size % args.schedule_chunk:
            raise ConfigError(f"--schedule-chunk {args.schedule_chunk} must divide f = {cfg.buffer_size}")
        if args.slot_decay != 1.0 and cfg.kind != "rnrdp":
            raise ConfigError(f"--slot-decay {args.slot_decay:g} applies to RNR-DP's buffer slots; DP trains every "
                              "chunk position alike")
        if args.state_dropout and not cfg.is_visual:
            raise ConfigError(f"--state-dropout {args.state_dropout:g} applies to visual policies; this one has no "
                              "camera (its demos have no camera stream, or --image-keys none)")
        if rank0 and cfg.is_visual:
            print(f"rnrdp-train: cameras {', '.join(cfg.image_keys)} ({cfg.image_encoder} encoder, crop "
                  f"{cfg.image_crop or 'none'}); conditioning {cfg.frame_dim} per frame", flush=True)
        tcfg = TrainConfig(
            iters=args.iters,
            batch_size=args.batch_size,
            lr=args.lr,
            warmup_steps=args.warmup_steps,
            schedule=args.schedule,
            p_linear=args.p_linear,
            schedule_chunk=args.schedule_chunk,
            p_ladder=args.p_ladder,
            levels_per=args.levels_per,
            loss_weight=args.loss_weight,
            snr_gamma=args.snr_gamma,
            slot_decay=args.slot_decay,
            state_dropout=args.state_dropout,
            seed=args.seed,
            ckpt_every=args.ckpt_every,
            norm_min_range=args.norm_min_range or None,
            precision=args.precision,
            diag_windows=args.diag_windows,
            holdout_episodes=args.holdout_episodes,
            cp_skip=args.cp_skip,
            cp_dsm_weight=args.cp_dsm_weight,
            cp_edm_steps=args.cp_edm_steps,
        )
    except (ConfigError, DatasetError, CheckpointError) as e:
        return fail(e)
    # a format's own record (a LeRobot dataset's codebase version, fps and stats) goes with it
    data_info = {"data_file": str(data), "data_sha256": demos.sha256, "data_env_id": demos.env_id,
                 **getattr(demos, "provenance", {})}
    try:
        summary = train(
            cfg,
            tcfg,
            demos.episodes,
            args.out,
            device=args.device,
            resume=args.resume,
            data_info=data_info,
            progress=not args.no_progress,
            log=lambda line: print(line, flush=True),
            log_every=args.log_every or None,
            teacher=teacher,
        )
    except (TrainError, DatasetError) as e:  # DatasetError: a frame stream found damaged when read
        return fail(e)
    if rank0:
        print(json.dumps({k: summary[k] for k in ("out", "iterations", "final_loss", "seconds", "precision", "buffer_use")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
