"""Training visual policies: frame windows read lazily per batch, the right frames for each
window (start padding included), end-to-end training from an HDF5 frame file, and the
``rnrdp-train`` image flags."""

from __future__ import annotations

import argparse
import dataclasses

import h5py
import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint, load_policy
from rnrdp.config import ConfigError, PolicyConfig, TrainConfig
from rnrdp.data import Episode
from rnrdp.data.frames import ArrayFrames, HDF5Frames
from rnrdp.train import cli
from rnrdp.policy import build_model
from rnrdp.schedule import make_schedule
from rnrdp.train.loop import TrainError, diffusion_loss, train
from rnrdp.train.windows import build_windows

H = W = 16
TINY = dict(buffer_size=6, down_dims=(16, 32, 64), step_embed_dim=16, task="toy", image_feature_dim=8)


class CountingFrames(ArrayFrames):
    """ArrayFrames that records how many frames each read asked for."""

    def __init__(self, frames):
        super().__init__(frames)
        self.reads: list[int] = []

    def read(self, idx):
        self.reads.append(len(idx))
        return super().read(idx)


def stamped(ep: int, T: int, channels: int = 3, dtype=np.uint8) -> np.ndarray:
    """Frames whose pixel (0, 0, 0) says which episode and step they are."""
    f = np.zeros((T, H, W, channels), dtype)
    f[:, 0, 0, 0] = ep * 40 + np.arange(T)
    return f


def episodes(n=3, T=12, frames_cls=CountingFrames, depth=False):
    rng = np.random.default_rng(0)
    out = []
    for e in range(n):
        imgs = {"front_rgb": frames_cls(stamped(e, T + 1))}
        if depth:
            imgs["wrist_depth"] = frames_cls(stamped(e, T + 1, 1, np.uint16) * 10)
        out.append(Episode(obs=rng.normal(size=(T + 1, 4)).astype(np.float32),
                           actions=rng.uniform(-1, 1, (T, 2)).astype(np.float32), images=imgs))
    return out


def vcfg(kind="rnrdp", depth=False, **kw):
    keys = ["front_rgb"] + (["wrist_depth"] if depth else [])
    shapes = [[H, W, 3]] + ([[H, W, 1]] if depth else [])
    return PolicyConfig(kind=kind, obs_dim=4, action_dim=2, action_horizon=4, image_keys=keys, image_shapes=shapes,
                        image_crop=(14, 14), **{**TINY, **kw})


def test_windows_read_only_the_batch_frames_and_the_right_ones():
    eps = episodes()
    cfg = vcfg(obs_horizon=3)
    win = build_windows(eps, cfg)
    assert all(not e.images["front_rgb"].reads for e in eps)  # building reads no frame
    idx = torch.tensor([0, 1, 13, 30])  # ep 0 t = 0, 1; ep 1 t = 1; ep 2 t = 6 (rows 4..6)
    imgs = win.gather_images(idx)
    fr = imgs["front_rgb"]
    assert fr.shape == (4, 3, H, W, 3) and fr.dtype == torch.uint8
    stamps = fr[:, :, 0, 0, 0].tolist()
    assert stamps == [[0, 0, 0], [0, 0, 1], [40, 40, 41], [84, 85, 86]]  # start padding repeats frame 0
    # at most B * T_o frames were read, one read per episode touched
    assert sum(sum(e.images["front_rgb"].reads) for e in eps) == 12
    assert [len(e.images["front_rgb"].reads) for e in eps] == [1, 1, 1]


def test_depth_windows_come_out_as_int32():
    win = build_windows(episodes(depth=True), vcfg(depth=True))
    d = win.gather_images(torch.tensor([5]))["wrist_depth"]
    assert d.dtype == torch.int32 and d[0, -1, 0, 0, 0] == 50


def test_episode_without_the_camera_is_refused_by_name():
    eps = episodes()
    with pytest.raises(ValueError, match=r"no camera stream \['wrist_depth'\]"):
        build_windows(eps, vcfg(depth=True))
    with pytest.raises(ValueError, match=r"images\['front_rgb'\] frames are \(16, 16, 3\), the config says \(20, 16, 3\)"):
        build_windows(eps, vcfg().replace(image_shapes=((20, 16, 3),)))


def test_state_windows_have_no_images():
    rng = np.random.default_rng(0)
    eps = [Episode(obs=rng.normal(size=(9, 4)).astype(np.float32), actions=np.zeros((8, 2), np.float32))]
    win = build_windows(eps, PolicyConfig(kind="rnrdp", obs_dim=4, action_dim=2, **{k: v for k, v in TINY.items()
                                                                                  if k != "image_feature_dim"}))
    assert win.images is None and win.gather_images(torch.tensor([0])) is None


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_train_a_visual_policy_from_an_hdf5_frame_file(tmp_path, kind):
    T, n = 12, 3
    path = tmp_path / "frames.h5"
    with h5py.File(path, "w") as f:
        for e in range(n):
            f.create_dataset(f"ep{e}/front_rgb", data=stamped(e, T + 1), chunks=(1, H, W, 3))
            f.create_dataset(f"ep{e}/wrist_depth", data=stamped(e, T + 1, 1, np.uint16), chunks=(1, H, W, 1))
    rng = np.random.default_rng(1)
    with h5py.File(path, "r") as f:
        eps = [Episode(obs=rng.normal(size=(T + 1, 4)).astype(np.float32),
                       actions=rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                       images={k: HDF5Frames.of(path, f[f"ep{e}/{k}"]) for k in ("front_rgb", "wrist_depth")})
               for e in range(n)]
    cfg = vcfg(kind, depth=True)
    lines: list[str] = []
    out = tmp_path / "v.pt"
    summary = train(cfg, TrainConfig(iters=4, batch_size=8, warmup_steps=1, ckpt_every=2, precision="fp32"), eps, out,
                    device="cpu", progress=False, log=lines.append)
    assert np.isfinite(summary["final_loss"])
    if kind == "rnrdp":  # the buffer-use diagnostic swaps camera frames with the state
        assert load_checkpoint(out).provenance["buffer_use"]["obs_change"] > 0
    else:
        assert any("Diffusion Policy has no relay buffer" in line for line in lines), lines
    # both kinds say whether they look at their camera, in the log and the provenance
    assert any(line.startswith("camera use: first action change ") for line in lines), lines
    cam = load_checkpoint(out).provenance["camera_use"]
    assert cam["camera_change"] >= 0 and cam["state_change"] > 0 and cam["n"] >= 2
    ck = load_checkpoint(out)
    assert ck.config == cfg
    assert any(k.startswith("obs_encoder.") for k in ck.weights)
    pol = load_policy(out, **({"sampler": "ddim", "num_inference_steps": 2} if kind == "dp" else {}))
    fr = {"state": torch.zeros(1, 4), "front_rgb": torch.zeros(1, H, W, 3, dtype=torch.uint8),
          "wrist_depth": torch.zeros(1, H, W, 1, dtype=torch.int32)}
    a, _ = pol.act(pol.new_state(0), fr)
    assert a.shape == (1, 2) and torch.isfinite(a).all()


def test_a_visual_run_resumes_to_more_iterations(tmp_path):
    # the saved config comes back from JSON with lists where the live one has tuples
    # (image keys, shapes, crop); a resume with the same settings must still be accepted
    out = tmp_path / "r.pt"
    tc = dict(batch_size=8, warmup_steps=1, precision="fp32", diag_windows=0)
    train(vcfg(), TrainConfig(iters=2, **tc), episodes(), out, device="cpu", progress=False, log=None)
    lines: list[str] = []
    train(vcfg(), TrainConfig(iters=4, **tc), episodes(), out, device="cpu", progress=False, log=lines.append,
          resume=True)
    assert load_checkpoint(out).provenance["iterations"] == 4
    with pytest.raises(TrainError, match=r"image_crop 14,14 \(saved\) vs 12,12 \(now\)"):
        train(dataclasses.replace(vcfg(), image_crop=(12, 12)), TrainConfig(iters=6, **tc), episodes(), out, device="cpu", progress=False,
              log=None, resume=True)


def test_the_loss_trains_the_encoder():
    cfg = vcfg()
    model = build_model(cfg).train()
    win = build_windows(episodes(), cfg)
    obs, act = win.gather(torch.arange(8))
    loss = diffusion_loss(model, cfg, TrainConfig(), make_schedule(cfg.num_train_steps), obs, act,
                          torch.Generator().manual_seed(0), "fp32", win.gather_images(torch.arange(8)))
    loss.backward()
    grads = [p.grad for p in model.obs_encoder.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_visual_training_refuses_ddp(tmp_path, monkeypatch):
    import rnrdp.train.loop as loop

    monkeypatch.setattr(loop, "init_distributed", lambda device: loop.DistInfo(rank=0, world=2, local_rank=0))
    with pytest.raises(TrainError, match="one process"):
        train(vcfg(), TrainConfig(iters=1, batch_size=8, warmup_steps=1, diag_windows=0), episodes(), tmp_path / "x.pt",
              device="cpu", progress=False, log=None)


STREAMS = {"front_rgb": ((96, 96, 3), "uint8"), "wrist_depth": ((64, 80, 1), "uint16")}


def _args(**kw):
    base = dict(image_keys="all", image_encoder="small", crop="auto")
    return argparse.Namespace(**{**base, **kw})


def test_image_flags_pick_keys_and_crop():
    o = cli.image_options(_args(), STREAMS)
    assert o["image_keys"] == ["front_rgb", "wrist_depth"] and o["image_crop"] == (56, 70)  # 7/8 of the smallest
    o = cli.image_options(_args(image_keys="front_rgb", crop="84", image_encoder="resnet18"), STREAMS)
    assert o == dict(image_keys=["front_rgb"], image_shapes=[(96, 96, 3)], image_encoder="resnet18", image_crop=(84, 84))
    assert cli.image_options(_args(crop="none", image_keys="front_rgb"), STREAMS)["image_crop"] is None
    assert cli.image_options(_args(image_keys="none"), STREAMS) == {}
    assert cli.image_options(_args(), {}) == {}  # state demos: a state policy
    with pytest.raises(ConfigError, match=r"--image-keys \['side_rgb'\].*front_rgb, wrist_depth"):
        cli.image_options(_args(image_keys="side_rgb"), STREAMS)
    with pytest.raises(ConfigError, match="--crop 'big'"):
        cli.image_options(_args(crop="big"), STREAMS)
    with pytest.raises(ConfigError, match="--image-keys"):
        cli.image_options(_args(image_keys="front_rgb"), {})


class _Captures(torch.nn.Module):
    """Records the per-frame conditioning the loss feeds the network."""

    def __init__(self, cfg):
        super().__init__()
        from rnrdp.vision import ImageEncoder

        self.obs_encoder, self.cfg, self.seen = ImageEncoder(cfg), cfg, None
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, x, levels, cond):
        self.seen = cond.view(x.shape[0], self.cfg.obs_horizon, -1).detach()
        return x * self.w


def test_state_dropout_blanks_the_state_of_that_share_of_samples_only():
    cfg = vcfg()
    win = build_windows(episodes(n=3, T=40), cfg)
    idx = torch.arange(96)
    obs, act = win.gather(idx)
    obs = obs + 5.0  # no real state window is all zeros
    imgs = win.gather_images(idx)
    model = _Captures(cfg).train()
    seen = {}
    for p in (0.0, 0.5):
        diffusion_loss(model, cfg, TrainConfig(state_dropout=p), make_schedule(cfg.buffer_size), obs, act,
                       torch.Generator().manual_seed(0), "fp32", imgs)
        seen[p] = model.seen
    state, cam = seen[0.5][..., :4], seen[0.5][..., 4:]
    blank = (state == 0).all(dim=2).all(dim=1)
    assert 25 <= int(blank.sum()) <= 71  # about half of 96
    assert bool(((state != 0).all(dim=2).all(dim=1) | blank).all())  # a whole window or nothing
    assert not bool((seen[0.0][..., :4] == 0).any())
    # the camera features stay: only the state is blanked
    assert cam.shape[-1] == cfg.image_feature_dim and bool(cam.abs().sum() > 0)


def test_state_dropout_is_validated():
    with pytest.raises(ConfigError, match=r"state_dropout=1.0 \(expected 0 <= p < 1\)"):
        TrainConfig(state_dropout=1.0)
