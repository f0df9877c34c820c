"""Diagnostics of visual policies: the camera-use measure (does the action follow the frames
or only the state?) for both kinds, and the buffer-use measure swapping frames with the state."""

from __future__ import annotations

import pytest
import torch

from rnrdp.config import PolicyConfig
from rnrdp.data import Episode
from rnrdp.data.frames import ArrayFrames
from rnrdp.dp import DiffusionPolicy
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.relay import RelayPolicy
from rnrdp.train.camera_use import IGNORES_CAMERA_RATIO, camera_sensitivity, run_camera_use
from rnrdp.train.diagnostics import buffer_sensitivity
from rnrdp.vision import ImageEncoder

H = W = 16


def vcfg(kind="rnrdp"):
    return PolicyConfig(kind=kind, obs_dim=4, action_dim=2, action_horizon=4, buffer_size=6, down_dims=(16, 32, 64),
                        step_embed_dim=16, task="toy", image_feature_dim=8, image_keys=["front_rgb"],
                        image_shapes=[[H, W, 3]], image_crop=(14, 14), prediction_type="sample")


class Reads(torch.nn.Module):
    """A sample-prediction denoiser that answers from one part of its per-frame conditioning:
    the state (``part="state"``) or the camera features (``part="camera"``), never its input."""

    def __init__(self, cfg, part):
        super().__init__()
        self.obs_encoder, self.cfg, self.part = ImageEncoder(cfg), cfg, part

    def forward(self, x, levels, cond):
        c = cond.view(x.shape[0], self.cfg.obs_horizon, -1)
        c = c[..., : self.cfg.obs_dim] if self.part == "state" else c[..., self.cfg.obs_dim:]
        return torch.zeros_like(x) + torch.tanh(c.mean(dim=(1, 2)))[:, None, None]


def windows(cfg, n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, cfg.obs_horizon, cfg.obs_dim, generator=g),
            torch.randn(n, cfg.buffer_size, cfg.action_dim, generator=g),
            {"front_rgb": torch.randint(0, 256, (n, cfg.obs_horizon, H, W, 3), generator=g, dtype=torch.uint8)})


def policy(kind, part):
    cfg = vcfg(kind)
    norms = (MinMaxNormalizer.fit(torch.randn(64, cfg.obs_dim)), MinMaxNormalizer.fit(torch.rand(64, 2) * 2 - 1))
    if kind == "rnrdp":
        return RelayPolicy(cfg, Reads(cfg, part), *norms)
    return DiffusionPolicy(cfg, Reads(cfg, part), *norms, sampler="ddim", num_inference_steps=2)


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_camera_use_tells_a_camera_policy_from_a_state_policy(kind):
    cfg = vcfg(kind)
    state, _, imgs = windows(cfg)
    looks = camera_sensitivity(policy(kind, "camera"), state, imgs)
    blind = camera_sensitivity(policy(kind, "state"), state, imgs)
    assert looks.camera_change > 1e-3 and looks.state_change < 1e-6 and not looks.ignores_camera
    assert looks.warning() is None and looks.to_dict()["ratio"] is None  # inf: only the camera matters
    assert blind.state_change > 1e-3 and blind.camera_change < 1e-6
    assert blind.ratio < IGNORES_CAMERA_RATIO and blind.ignores_camera
    assert "barely looks at its camera" in blind.warning()
    assert blind.line().startswith(f"camera use: first action change {blind.camera_change:.3g} when only the camera")


def test_camera_use_needs_a_visual_policy_and_paired_windows():
    cfg = vcfg()
    state, _, imgs = windows(cfg)
    with pytest.raises(ValueError, match="need >= 2 windows"):
        camera_sensitivity(policy("rnrdp", "camera"), state[:5], imgs)
    plain = PolicyConfig(kind="rnrdp", obs_dim=4, action_dim=2, buffer_size=6, down_dims=(16, 32, 64),
                         step_embed_dim=16)
    from rnrdp.policy import build_model

    norms = MinMaxNormalizer.fit(torch.randn(8, 4)), MinMaxNormalizer.fit(torch.randn(8, 2))
    with pytest.raises(ValueError, match="no camera"):
        camera_sensitivity(RelayPolicy(plain, build_model(plain), *norms), state, imgs)


def test_run_camera_use_reads_episode_frames():
    g = torch.Generator().manual_seed(1)
    eps = [Episode(obs=torch.randn(13, 4, generator=g).numpy(), actions=(torch.rand(12, 2, generator=g) * 2 - 1).numpy(),
                   images={"front_rgb": ArrayFrames(torch.randint(0, 256, (13, H, W, 3), generator=g,
                                                                  dtype=torch.uint8).numpy())}) for _ in range(2)]
    entry, lines = run_camera_use(policy("rnrdp", "camera"), eps, windows="windows of 2 episodes", n=10)
    assert entry["n"] == 10 and entry["camera_change"] > 1e-3 and not entry["ignores_camera"]
    assert len(lines) == 1 and lines[0].endswith("10 windows of 2 episodes)")
    entry, lines = run_camera_use(policy("rnrdp", "state"), eps, windows="w", n=10)
    assert entry["ignores_camera"] and len(lines) == 2 and lines[1].startswith("WARNING")
    assert run_camera_use(policy("rnrdp", "camera"), [], windows="w")[0] == {"skipped": "only 0 window(s) to measure"}


@pytest.mark.parametrize("part", ["state", "camera"])
def test_buffer_use_of_a_visual_policy_swaps_frames_with_the_state(part):
    cfg = vcfg()
    obs, act, imgs = windows(cfg)
    use = buffer_sensitivity(Reads(cfg, part), cfg, obs, act, images=imgs, n=16)
    assert use.buffer_change < 1e-6 and use.obs_change > 1e-4  # a camera-only network's frames were swapped too
    with pytest.raises(ValueError, match="camera frames"):
        buffer_sensitivity(Reads(cfg, part), cfg, obs, act, n=16)
