"""Training windows cut from demonstration episodes.

For a sample at time ``t`` of an episode:

* observation window ``obs[t - T_o + 1 .. t]``, the start padded by repeating ``obs[0]``;
* RNR-DP action window ``actions[t .. t + f - 1]`` (starts at the last observed step);
* Diffusion Policy chunk ``actions[t - T_o + 1 .. t - T_o + T_p]`` (its executed actions
  start at index ``T_o - 1``), the start padded by repeating ``actions[0]``.

Past an episode's end actions are padded: ``repeat`` repeats the last action (absolute
joint targets); ``delta`` pads zero deltas and keeps the last gripper value (the last dim).
Windows are gathered from one flat padded tensor by index, so a batch is two gathers.

Camera frames (visual policies) never sit in memory as a whole: :class:`ImageWindows`
records, for every flat obs row, which episode and frame it is, and a batch reads just its
``B x T_o`` frames per camera through :meth:`rnrdp.data.frames.FrameSeq.read`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor

from rnrdp.config import PolicyConfig


class EpisodeLike(Protocol):
    obs: np.ndarray  # (T or T+1, C_o)
    actions: np.ndarray  # (T, C_a)


def action_padding(actions: np.ndarray, n: int, pad_mode: str) -> np.ndarray:
    """``n`` rows to append after ``actions (T, C_a)``."""
    last = actions[-1]
    if pad_mode == "repeat":
        return np.repeat(last[None], n, axis=0)
    pad = np.zeros((n, actions.shape[1]), dtype=actions.dtype)
    pad[:, -1] = last[-1]
    return pad


@dataclass
class ImageWindows:
    """Lazy camera frames of the flat obs rows: row ``r`` is frame ``frame_row[r]`` of
    episode ``frame_ep[r]`` (start padding repeats frame 0, as the obs window does)."""

    streams: dict[str, list]  # image key -> one FrameSeq per episode
    frame_ep: np.ndarray  # (N_obs_rows,) int
    frame_row: np.ndarray  # (N_obs_rows,) int

    def read(self, rows: np.ndarray) -> dict[str, Tensor]:
        """Flat obs ``rows (B, T)`` -> ``{key: (B, T, H, W, C)}`` raw frames (uint16 depth as
        int32: torch has no uint16 arithmetic); one read per episode and camera."""
        flat = rows.reshape(-1)
        eps, fr = self.frame_ep[flat], self.frame_row[flat]
        out = {}
        for key, seqs in self.streams.items():
            buf = None
            for e in np.unique(eps):
                sel = np.flatnonzero(eps == e)
                frames = seqs[e].read(fr[sel])
                if buf is None:
                    buf = np.empty((flat.size, *frames.shape[1:]), dtype=np.int32 if frames.dtype == np.uint16 else frames.dtype)
                buf[sel] = frames
            out[key] = torch.from_numpy(buf.reshape(*rows.shape, *buf.shape[1:]))
        return out


@dataclass
class WindowIndex:
    """Flat padded data plus the start row of every sample's windows."""

    obs: Tensor  # (N_obs_rows, C_o) raw, padded per episode
    actions: Tensor  # (N_act_rows, C_a) raw, padded per episode
    obs_start: Tensor  # (S,) long: row of the first obs of each sample's window
    act_start: Tensor  # (S,) long
    obs_horizon: int
    act_horizon: int
    images: ImageWindows | None = None

    def __len__(self) -> int:
        return int(self.obs_start.shape[0])

    def gather(self, idx: Tensor) -> tuple[Tensor, Tensor]:
        """``idx (B,)`` -> obs windows ``(B, T_o, C_o)`` and action windows ``(B, L, C_a)``."""
        o = self.obs[self.obs_start[idx, None] + torch.arange(self.obs_horizon)]
        a = self.actions[self.act_start[idx, None] + torch.arange(self.act_horizon)]
        return o, a

    def gather_images(self, idx: Tensor) -> dict[str, Tensor] | None:
        """``idx (B,)`` -> the obs windows' frames ``{key: (B, T_o, H, W, C)}`` (None: no cameras)."""
        if self.images is None:
            return None
        rows = (self.obs_start[idx, None] + torch.arange(self.obs_horizon)).numpy()
        return self.images.read(rows)


def _episode_images(ep: EpisodeLike, cfg: PolicyConfig, i: int) -> Mapping:
    """The episode's streams of ``cfg.image_keys``, checked against the config's shapes."""
    imgs = getattr(ep, "images", None) or {}
    missing = [k for k in cfg.image_keys if k not in imgs]
    if missing:
        raise ValueError(f"episode {i} has no camera stream {missing} (it has {sorted(imgs)})")
    for k, shp in zip(cfg.image_keys, cfg.image_shapes):
        if tuple(imgs[k].shape[1:]) != tuple(shp):
            raise ValueError(f"episode {i}: images[{k!r}] frames are {tuple(imgs[k].shape[1:])}, the config says {tuple(shp)}")
    return imgs


def build_windows(episodes: Sequence[EpisodeLike], cfg: PolicyConfig) -> WindowIndex:
    T_o, L = cfg.obs_horizon, cfg.horizon
    lead = T_o - 1 if cfg.kind in ("dp", "cp", "edm") else 0  # DP (and CP, EDM) chunks start T_o - 1 steps before t
    obs_rows, act_rows, obs_start, act_start = [], [], [], []
    streams: dict[str, list] = {k: [] for k in cfg.image_keys}
    frame_ep, frame_row = [], []
    n_obs = n_act = 0
    for i, ep in enumerate(episodes):
        actions = np.asarray(ep.actions, dtype=np.float32)
        T = actions.shape[0]
        if T == 0:
            continue
        if cfg.is_visual:
            imgs = _episode_images(ep, cfg, i)
            for k in cfg.image_keys:
                streams[k].append(imgs[k])
            frame_ep.append(np.full(T_o - 1 + T, len(streams[cfg.image_keys[0]]) - 1))
            frame_row.append(np.concatenate([np.zeros(T_o - 1, np.int64), np.arange(T)]))
        obs = np.asarray(ep.obs, dtype=np.float32)[:T]  # ManiSkill's final obs has no action
        o = np.concatenate([np.repeat(obs[:1], T_o - 1, axis=0), obs])
        a = np.concatenate([np.repeat(actions[:1], lead, axis=0), actions, action_padding(actions, L, cfg.pad_mode)])
        obs_rows.append(o)
        act_rows.append(a)
        obs_start.append(n_obs + np.arange(T))
        act_start.append(n_act + np.arange(T))
        n_obs += len(o)
        n_act += len(a)
    if not obs_rows:
        raise ValueError("no non-empty episodes to train on")
    return WindowIndex(
        obs=torch.from_numpy(np.concatenate(obs_rows)),
        actions=torch.from_numpy(np.concatenate(act_rows)),
        obs_start=torch.from_numpy(np.concatenate(obs_start)).long(),
        act_start=torch.from_numpy(np.concatenate(act_start)).long(),
        obs_horizon=T_o,
        act_horizon=L,
        images=ImageWindows(streams, np.concatenate(frame_ep), np.concatenate(frame_row)) if cfg.is_visual else None,
    )
