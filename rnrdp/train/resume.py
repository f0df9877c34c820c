"""Continuing a training run: the ``.resume`` state beside a checkpoint, and the check that
this run's settings may continue it (a refusal names each differing setting and its flag)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import torch

from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.train.errors import TrainError


def resume_path(out: Path) -> Path:
    """``OUT.resume``, beside the checkpoint for both forms (a ``.pt`` file or a folder): a
    folder is replaced whole at every save, so state kept inside it would be dropped."""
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


def announce_resume(out: Path, cfg: PolicyConfig, tcfg: TrainConfig, say: Callable[[str], None]) -> dict[str, Any]:
    """The saved training state beside ``out`` (``load_resume``), and a line saying where
    the run continues from."""
    rpath = resume_path(out)
    st = load_resume(rpath, cfg, tcfg)
    done = " (nothing left to train)" if int(st["iter"]) == tcfg.iters else ""
    say(f"rnrdp-train: resuming from iteration {int(st['iter'])} of {tcfg.iters} ({rpath}){done}")
    return st
