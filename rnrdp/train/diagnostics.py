"""Buffer-use diagnostic: does the executed action depend on the relay buffer, or only on the
observations?

RNR-DP's action is meant to be *committed gradually*: a slot enters the buffer as noise and
is refined over ``f`` steps, so what it becomes depends on what the buffer already holds.  A
network can instead learn to ignore its noisy input and regress the action from the last
``T_o`` observations (observed on the sample-prediction Relocate checkpoint: swapping the
buffer moved the action by 0.014, swapping the observations by 0.63).  It is then a per-step
regressor, the regime in which Diffusion Policy at ``T_a = 1`` also fails.

On demo windows, with the buffer in its steady-state layout -- each window's clean action
sequence noised at the linear levels ``0..f-1`` -- one relay step gives the executed action
(slot 0's denoised output, :meth:`rnrdp.relay.RelayPolicy.relay_step`).  Then:

* ``buffer_change``: mean |change| of that action (normalised units, over windows and action
  dims) when every window's buffer is replaced by another window's (a derangement);
* ``obs_change``: the same when the observation windows are swapped instead;
* ``ratio = buffer_change / obs_change``.  Below :data:`IGNORES_BUFFER_RATIO` the network
  ignores its buffer.

For a visual policy "the observations" are everything it sees: the state window and the
camera frames are swapped together (whether it looks at the camera at all is
:mod:`rnrdp.train.camera_use`'s question).

Note that with epsilon prediction slot 0's action is ``(x - sqrt(1 - abar_0) eps) / sqrt(abar_0)``
with ``abar_0`` close to 1, so the buffer passes through unless the network learns to cancel
it; the measure is the same in both prediction types: how much the *executed action* moves.

Diffusion Policy has no relay buffer (its chunk starts from fresh noise), so the diagnostic
is RNR-DP's only: :func:`run_diagnostic` returns a ``skipped`` note for ``kind="dp"``.

    python -m rnrdp.train.diagnostics --ckpt relocate.pt --data demos [--last-episodes K] [-n 256]

(for a visual checkpoint, of either kind, it also prints :mod:`rnrdp.train.camera_use`'s line)
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import Tensor

from rnrdp.config import PolicyConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.schedule import add_noise, ddpm_step, make_schedule
from rnrdp.train.windows import EpisodeLike, build_windows
from rnrdp.vision import frame_conditioning

IGNORES_BUFFER_RATIO = 0.05  # below this, the network is a per-step regressor

Denoiser = Callable[[Tensor, Tensor, Tensor], Tensor]  # (B, f, C_a), (1, f), (B, T_o*C_o) -> (B, f, C_a)


@dataclass(frozen=True)
class BufferUse:
    buffer_change: float  # mean |delta executed action| when the buffer is swapped
    obs_change: float  # ... when the observation window is swapped
    ratio: float  # buffer_change / obs_change (inf when only the buffer matters)
    n: int  # windows measured
    windows: str  # where they came from, for the report line

    @property
    def ignores_buffer(self) -> bool:
        return self.ratio < IGNORES_BUFFER_RATIO

    def line(self) -> str:
        return (
            f"buffer use: action change {self.buffer_change:.3g} when the buffer is swapped, "
            f"{self.obs_change:.3g} when the observations are (ratio {self.ratio:.3g}; {self.n} {self.windows})"
        )

    def warning(self) -> str | None:
        if not self.ignores_buffer:
            return None
        return (
            f"WARNING: the network ignores its relay buffer (ratio {self.ratio:.3g} < {IGNORES_BUFFER_RATIO}): "
            "each action is a fresh function of the last T_o observations, a per-step regressor, not a "
            "gradually committed RNR-DP action (epsilon prediction, a larger f or more training may help)"
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if not math.isfinite(self.ratio):  # JSON has no inf; None = the observations do not matter at all
            d["ratio"] = None
        d["threshold"] = IGNORES_BUFFER_RATIO
        d["ignores_buffer"] = self.ignores_buffer
        return d


def _derangement(n: int, g: torch.Generator) -> Tensor:
    """``(n,)`` long: a random permutation with no fixed point (every window gets another's)."""
    p = torch.randperm(n, generator=g)
    out = torch.empty_like(p)
    out[p] = p.roll(-1)  # p[k] -> p[k+1], a single n-cycle
    return out


@torch.no_grad()
def executed_action(model: Denoiser, cfg: PolicyConfig, schedule, buffer: Tensor, obs: Tensor) -> Tensor:
    """One relay step's executed action: ``buffer (B, f, C_a)`` at levels ``0..f-1``,
    ``obs (B, T_o, C_o)`` (normalised) -> slot 0's clean output ``(B, C_a)``."""
    levels = torch.arange(cfg.buffer_size, device=buffer.device)[None]
    out = model(buffer, levels, obs.flatten(1))
    # slot 0 steps from level 0 to clean, which adds no noise: zeros keep the result deterministic
    return ddpm_step(schedule, out, buffer, levels, torch.zeros_like(buffer), cfg.prediction_type)[:, 0]


@torch.no_grad()
def buffer_sensitivity(
    policy_or_model: Any,
    cfg: PolicyConfig | None,
    obs: Tensor,
    actions: Tensor,
    *,
    n: int = 256,
    seed: int = 0,
    windows: str = "windows",
    images: Mapping[str, Tensor] | None = None,
) -> BufferUse:
    """Measure how much the executed action depends on the buffer versus the observations.

    Args:
        policy_or_model: a :class:`rnrdp.relay.RelayPolicy` (its network is used), or any
            denoiser ``model(actions (B, f, C_a), levels (1, f), obs_cond (B, T_o*C_o))``.
        cfg: the RNR-DP config (None: the policy's).
        obs: normalised observation windows ``(N, T_o, C_o)``.
        actions: their normalised clean action windows ``(N, f, C_a)``.
        n: windows to measure (a seeded random subset when ``N > n``; all otherwise, N >= 2).
        windows: description of where the windows came from, for :meth:`BufferUse.line`.
        images: a visual policy's raw frames of the same windows ``{key: (N, T_o, H, W, C)}``,
            encoded by the model's ``obs_encoder`` (centre crop) into the conditioning.
    """
    if hasattr(policy_or_model, "net") and hasattr(policy_or_model, "cfg"):
        cfg = cfg or policy_or_model.cfg
        model = policy_or_model.net
    else:
        model = policy_or_model
    if cfg is None or cfg.kind != "rnrdp":
        raise ValueError("buffer_sensitivity needs an rnrdp config (Diffusion Policy has no relay buffer)")
    if obs.shape[0] != actions.shape[0] or obs.shape[0] < 2:
        raise ValueError(f"need >= 2 paired windows, got obs {tuple(obs.shape)} and actions {tuple(actions.shape)}")
    if actions.shape[1:] != (cfg.buffer_size, cfg.action_dim) or obs.shape[1:] != (cfg.obs_horizon, cfg.obs_dim):
        raise ValueError(
            f"windows must be obs (N, {cfg.obs_horizon}, {cfg.obs_dim}) and actions (N, {cfg.buffer_size}, "
            f"{cfg.action_dim}), got {tuple(obs.shape)} and {tuple(actions.shape)}"
        )
    was_training = getattr(model, "training", False)
    if was_training:
        model.eval()
    try:
        dev = next(iter(model.parameters())).device if hasattr(model, "parameters") else torch.device("cpu")
    except StopIteration:
        dev = torch.device("cpu")
    g = torch.Generator().manual_seed(seed)
    if cfg.is_visual and images is None:
        raise ValueError(f"a visual policy needs its windows' camera frames {list(cfg.image_keys)}")
    if obs.shape[0] > n:
        pick = torch.randperm(obs.shape[0], generator=g)[:n]
        obs, actions = obs[pick], actions[pick]
        images = {k: v[pick] for k, v in images.items()} if images is not None else None
    m = obs.shape[0]
    obs, actions = obs.to(dev, torch.float32), actions.to(dev, torch.float32)
    images = {k: v.to(dev) for k, v in images.items()} if cfg.is_visual else None
    schedule = make_schedule(cfg.buffer_size).to(dev)
    levels = torch.arange(cfg.buffer_size, device=dev)[None].expand(m, -1)
    noise = torch.randn(actions.shape, generator=g).to(dev)
    buffer = add_noise(schedule, actions, noise, levels)  # the relay buffer's steady-state layout
    perm = _derangement(m, g).to(dev)

    def cond(state: Tensor, frames: Mapping[str, Tensor] | None) -> Tensor:
        return frame_conditioning(model.obs_encoder, state, frames) if frames is not None else state

    try:
        c = cond(obs, images)
        base = executed_action(model, cfg, schedule, buffer, c)
        d_buf = (executed_action(model, cfg, schedule, buffer[perm], c) - base).abs().mean().item()
        swapped = {k: v[perm] for k, v in images.items()} if images is not None else None
        d_obs = (executed_action(model, cfg, schedule, buffer, cond(obs[perm], swapped)) - base).abs().mean().item()
    finally:
        if was_training:
            model.train()
    ratio = d_buf / d_obs if d_obs > 0 else (math.inf if d_buf > 0 else 0.0)
    return BufferUse(d_buf, d_obs, ratio, m, windows)


def diagnostic_windows(
    episodes: Sequence[EpisodeLike], cfg: PolicyConfig, obs_n: MinMaxNormalizer, act_n: MinMaxNormalizer
) -> tuple[Tensor, Tensor]:
    """Every window of ``episodes``, normalised: ``obs (N, T_o, C_o)``, ``actions (N, f, C_a)``."""
    try:
        win = build_windows(episodes, cfg)
    except ValueError:  # no non-empty episodes: nothing to measure
        return torch.zeros(0, cfg.obs_horizon, cfg.obs_dim), torch.zeros(0, cfg.horizon, cfg.action_dim)
    o, a = win.gather(torch.arange(len(win)))
    return obs_n.normalize(o), act_n.normalize(a)


def visual_windows(
    episodes: Sequence[EpisodeLike], cfg: PolicyConfig, obs_n: MinMaxNormalizer | None,
    act_n: MinMaxNormalizer | None, n: int, seed: int,
) -> tuple[Tensor, Tensor, dict[str, Tensor] | None]:
    """Up to ``n`` seeded windows of a visual policy's episodes: ``obs (N, T_o, C_o)``,
    ``actions (N, f, C_a)`` (normalised by ``obs_n`` / ``act_n``; raw where None) and their
    raw frames ``{key: (N, T_o, H, W, C)}``, read for these windows only."""
    try:
        win = build_windows(episodes, cfg)
    except ValueError:
        return torch.zeros(0, cfg.obs_horizon, cfg.obs_dim), torch.zeros(0, cfg.horizon, cfg.action_dim), None
    pick = torch.randperm(len(win), generator=torch.Generator().manual_seed(seed))[:n].sort().values
    o, a = win.gather(pick)
    o = obs_n.normalize(o) if obs_n is not None else o
    a = act_n.normalize(a) if act_n is not None else a
    return o, a, win.gather_images(pick)


def last_episodes(n_episodes: int) -> int:
    """How many of the last episodes the diagnostic uses when none are held out: 10%, >= 1."""
    return max(1, math.ceil(0.1 * n_episodes))


def _plural(k: int, word: str) -> str:
    return f"{k} {word}{'s' if k != 1 else ''}"


def run_diagnostic(
    model: Denoiser,
    cfg: PolicyConfig,
    episodes: Sequence[EpisodeLike],
    obs_n: MinMaxNormalizer,
    act_n: MinMaxNormalizer,
    *,
    windows: str,
    n: int = 256,
    seed: int = 0,
) -> tuple[dict[str, Any], list[str]]:
    """The diagnostic as ``rnrdp-train`` runs it on ``episodes``' windows (described by
    ``windows`` in the line, e.g. "windows of 3 held-out episodes"): ``(provenance entry,
    report lines)``; a warning line follows when the network ignores its buffer."""
    if cfg.kind != "rnrdp":
        note = ("not measured: the diagnostic reads RNR-DP's relay buffer, not SDP's chunks" if cfg.kind == "sdp"
                else "Diffusion Policy has no relay buffer" if cfg.kind == "dp"
                else "DP-EDM has no relay buffer" if cfg.kind == "edm"
                else "Consistency Policy has no relay buffer")
        return {"skipped": note}, [f"buffer use: skipped ({note})"]
    if cfg.is_visual:  # read frames for the measured windows only, not every window's
        o, a, imgs = visual_windows(episodes, cfg, obs_n, act_n, n, seed)
    else:
        (o, a), imgs = diagnostic_windows(episodes, cfg, obs_n, act_n), None
    if o.shape[0] < 2:
        note = f"only {o.shape[0]} window(s) to measure"
        return {"skipped": note}, [f"buffer use: skipped ({note})"]
    use = buffer_sensitivity(model, cfg, o, a, n=n, seed=seed, windows=windows, images=imgs)
    lines = [use.line()]
    if use.warning():
        lines.append(use.warning())
    return use.to_dict(), lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rnrdp.train.diagnostics", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="an RNR-DP checkpoint, or a visual one of either kind")
    p.add_argument("--data", required=True, help="its demonstrations (any rnrdp-train --data format)")
    p.add_argument("--last-episodes", type=int, help="measure on the last K episodes (default: 10%%, >= 1)")
    p.add_argument("-n", type=int, default=256, help="windows to measure")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    from rnrdp.checkpoint import CheckpointError, build_policy, load_checkpoint
    from rnrdp.data import DatasetError, load_demos

    try:
        ck = load_checkpoint(args.ckpt)
        demos = load_demos(args.data)
        dp_kw = {"sampler": "ddim", "num_inference_steps": 8} if ck.config.kind == "dp" else {}
        pol = build_policy(ck, compile=False, **dp_kw)
    except (CheckpointError, DatasetError) as e:
        print(f"diagnostics: error: {e}", file=sys.stderr)
        return 2
    if ck.config.kind != "rnrdp" and not ck.config.is_visual:
        print("diagnostics: error: Diffusion Policy has no relay buffer; pass an RNR-DP checkpoint", file=sys.stderr)
        return 2
    eps = demos.episodes
    k = args.last_episodes or last_episodes(len(eps))
    what = f"windows of the last {_plural(k, 'episode')} of {args.data}"
    if demos.sha256 and demos.sha256 == ck.provenance.get("data_sha256"):  # the checkpoint's own demos
        held = int(ck.provenance.get("holdout_episodes") or 0)
        what += ", held out of training" if k <= held else ", trained on"
    lines: list[str] = []
    if ck.config.kind == "rnrdp":
        lines += run_diagnostic(pol.model, ck.config, eps[-k:], ck.obs_normalizer, ck.action_normalizer, windows=what,
                                n=args.n, seed=args.seed)[1]
    if ck.config.is_visual:
        from rnrdp.train.camera_use import run_camera_use

        lines += run_camera_use(pol, eps[-k:], windows=what, n=args.n, seed=args.seed)[1]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
