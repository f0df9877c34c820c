"""Camera-use diagnostic: does a visual policy look at its camera, or steer by the state alone?

A visual policy gets the robot's own state (for Adroit Door, the hand's 27 joints) beside the
frames.  In demonstrations the state can predict the next action well on its own (the hand's
pose along its reach encodes where the expert was heading), so a network can fit the demos
while ignoring the camera, and then has nothing to tell it where the door is in a new
episode.  Measured on the first shipped visual Door pair: swapping only the camera frames
between windows moved the first action by 0.04, swapping only the hand's state by 0.72
(ratio 0.05).  For scale, the state Door pair, which sees the door in its state, moves by
0.30 when only the door / handle dimensions are swapped and by 0.45 for the hand's (0.65).

On demo windows, a fresh session per window (fixed noise seeds) observes the window's
``T_o`` frames and returns its first action through the policy's own path (RNR-DP: laddering
then one relay step; DP: one DDIM-8 chunk).  Then, in normalised action units:

* ``camera_change``: mean |change| of that action when every window's camera frames are
  replaced by another window's (a derangement), its state kept;
* ``state_change``: the same when the state windows are swapped and the frames kept;
* ``ratio = camera_change / state_change``.  Below :data:`IGNORES_CAMERA_RATIO` the
  network barely looks at its camera, and ``rnrdp-train`` warns.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from rnrdp.config import PolicyConfig
from rnrdp.train.diagnostics import _derangement, visual_windows
from rnrdp.train.windows import EpisodeLike

IGNORES_CAMERA_RATIO = 0.1  # below this, the state alone steers the policy


@dataclass(frozen=True)
class CameraUse:
    camera_change: float  # mean |delta first action| when only the camera frames are swapped
    state_change: float  # ... when only the state windows are
    ratio: float  # camera_change / state_change
    n: int  # windows measured
    windows: str  # where they came from, for the report line

    @property
    def ignores_camera(self) -> bool:
        return self.ratio < IGNORES_CAMERA_RATIO

    def line(self) -> str:
        return (
            f"camera use: first action change {self.camera_change:.3g} when only the camera frames are swapped, "
            f"{self.state_change:.3g} when only the state is (ratio {self.ratio:.3g}; {self.n} {self.windows})"
        )

    def warning(self) -> str | None:
        if not self.ignores_camera:
            return None
        return (
            f"WARNING: the network barely looks at its camera (ratio {self.ratio:.3g} < {IGNORES_CAMERA_RATIO}): "
            "it steers by the state alone and cannot see what the state does not hold (try --state-dropout, "
            "more iterations, or a camera in which the task's objects span more pixels)"
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if not math.isfinite(self.ratio):
            d["ratio"] = None
        d["threshold"] = IGNORES_CAMERA_RATIO
        d["ignores_camera"] = self.ignores_camera
        return d


def _first_actions(policy: Any, state: Tensor, images: Mapping[str, Tensor]) -> Tensor:
    """Fresh sessions (seeds ``0..N-1``) fed windows ``state (N, T_o, C_o)`` (raw) and
    ``images {key: (N, T_o, H, W, C)}`` -> their first actions ``(N, C_a)``, normalised."""
    n, t_o = state.shape[:2]
    st = policy.new_state(list(range(n)))

    def frame(t: int) -> dict[str, Tensor]:
        return {"state": state[:, t], **{k: v[:, t] for k, v in images.items()}}

    for t in range(t_o - 1):
        policy.observe(st, frame(t))
    a, _ = policy.act(st, frame(t_o - 1))
    return policy.action_normalizer.normalize(a)


@torch.no_grad()
def camera_sensitivity(
    policy: Any, state: Tensor, images: Mapping[str, Tensor], *, seed: int = 0, windows: str = "windows"
) -> CameraUse:
    """How much a visual policy's first action depends on its camera versus its state.

    Args:
        policy: a visual :class:`rnrdp.relay.RelayPolicy` or :class:`rnrdp.dp.DiffusionPolicy`.
        state: raw state windows ``(N, T_o, C_o)``, N >= 2.
        images: their raw frames ``{key: (N, T_o, H, W, C)}``.
    """
    if not policy.cfg.is_visual:
        raise ValueError("camera_sensitivity needs a visual policy (this one has no camera)")
    n = state.shape[0]
    if n < 2 or any(v.shape[:2] != state.shape[:2] for v in images.values()):
        raise ValueError(f"need >= 2 windows with frames for each, got state {tuple(state.shape)} and "
                         f"{ {k: tuple(v.shape) for k, v in images.items()} }")
    perm = _derangement(n, torch.Generator().manual_seed(seed))
    swapped = {k: v[perm] for k, v in images.items()}
    base = _first_actions(policy, state, images)
    d_cam = (_first_actions(policy, state, swapped) - base).abs().mean().item()
    d_state = (_first_actions(policy, state[perm], images) - base).abs().mean().item()
    ratio = d_cam / d_state if d_state > 0 else (math.inf if d_cam > 0 else 0.0)
    return CameraUse(d_cam, d_state, ratio, n, windows)


def run_camera_use(
    policy: Any,
    episodes: Sequence[EpisodeLike],
    *,
    windows: str,
    n: int = 256,
    seed: int = 0,
) -> tuple[dict[str, Any], list[str]]:
    """The diagnostic as ``rnrdp-train`` runs it on up to ``n`` of ``episodes``' windows:
    ``(provenance entry, report lines)``, a warning line when the camera is barely used."""
    cfg: PolicyConfig = policy.cfg
    state, _, imgs = visual_windows(episodes, cfg, None, None, n, seed)  # raw: the policy normalises
    if state.shape[0] < 2:
        note = f"only {state.shape[0]} window(s) to measure"
        return {"skipped": note}, [f"camera use: skipped ({note})"]
    use = camera_sensitivity(policy, state, imgs, seed=seed, windows=windows)
    lines = [use.line()] + ([use.warning()] if use.warning() else [])
    return use.to_dict(), lines
