"""Image encoders of visual policies: camera frames -> per-frame feature vectors.

Shapes: a camera's frames arrive as ``(N, H, W, C)`` (``uint8`` RGB, ``C = 3``, or
``uint16`` depth in millimetres, ``C = 1``), exactly as they travel on the wire and sit in
demo files.  :class:`ImageEncoder` maps a dict of them to ``(N, n_cameras * D)`` with ``D =
cfg.image_feature_dim``; a policy concatenates that to the normalised state of the same
frame, so one frame's conditioning is ``(C_o + n_cameras * D,)`` and the network sees
``T_o`` of them flattened, where the state window entered before (:mod:`rnrdp.model`).

Each camera has its own backbone (as in Diffusion Policy's robomimic encoder):

* ``small`` (the default, sized for CPUs): four 3x3 conv / GroupNorm / Mish layers
  (16, 32, 64, 64 channels; the first two stride 2, so the costly full-resolution layers are
  thin); ~0.07 M parameters, and a training step on 84x84 frames about a third of what
  32-channel full-resolution layers cost.
* ``resnet18``: ResNet-18 (basic blocks 2-2-2-2, 64..512 channels) with GroupNorm in place
  of BatchNorm and no global pooling, written here (no torchvision dependency); 11.2 M
  parameters, 45 MB in fp32, so a checkpoint with it does not fit a 25 MB budget.

Both end in spatial-softmax pooling: a 1x1 conv to ``D / 2`` keypoint maps, a softmax over
each map, and the expected ``(x, y)`` of each, in ``[-1, 1]``.

Normalisation is fixed, so nothing needs fitting or storing: RGB ``x / 127.5 - 1``, depth
``clip(x, 0, depth_max_mm) / depth_max_mm * 2 - 1``.  With ``cfg.image_crop`` a training
forward crops each frame at a random offset (augmentation) and an inference forward takes
the centre crop.
"""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor, nn

from rnrdp.config import PolicyConfig


def _gn(c: int) -> nn.GroupNorm:
    # 16 channels a group, as Diffusion Policy's replacement of ResNet's BatchNorm does
    return nn.GroupNorm(max(1, c // 16), c)


class SpatialSoftmax(nn.Module):
    """``(N, C, h, w)`` feature maps -> ``(N, 2K)``: the expected ``(x, y)`` of each of ``K``
    learned keypoint maps."""

    def __init__(self, c_in: int, keypoints: int):
        super().__init__()
        self.proj = nn.Conv2d(c_in, keypoints, 1)

    def forward(self, x: Tensor) -> Tensor:
        n, _, h, w = x.shape
        attn = self.proj(x).flatten(2).softmax(-1)  # (N, K, h*w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=attn.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=attn.dtype)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(h * w, 2)  # (h*w, 2) as (x, y)
        return (attn @ grid).flatten(1)


class SmallCNN(nn.Sequential):
    """``(N, C, H, W)`` -> ``(N, 64, ~H/4, ~W/4)``."""

    def __init__(self, c_in: int):
        layers: list[nn.Module] = []
        for ci, co, stride in ((c_in, 16, 2), (16, 32, 2), (32, 64, 1), (64, 64, 1)):
            layers += [nn.Conv2d(ci, co, 3, stride, 1), _gn(co), nn.Mish()]
        super().__init__(*layers)
        self.out_channels = 64


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block, GroupNorm instead of BatchNorm."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.act = nn.ReLU(inplace=True)
        self.down = (
            nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))
            if stride != 1 or c_in != c_out
            else nn.Identity()
        )

    def forward(self, x: Tensor) -> Tensor:
        out = self.act(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return self.act(out + self.down(x))


class ResNet18GN(nn.Sequential):
    """``(N, C, H, W)`` -> ``(N, 512, ~H/32, ~W/32)``: ResNet-18's stem and four stages."""

    def __init__(self, c_in: int):
        layers: list[nn.Module] = [
            nn.Conv2d(c_in, 64, 7, 2, 3, bias=False), _gn(64), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1)
        ]
        c = 64
        for co, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers += [BasicBlock(c, co, stride), BasicBlock(co, co, 1)]
            c = co
        super().__init__(*layers)
        self.out_channels = 512


def build_backbone(kind: str, c_in: int) -> nn.Module:
    if kind == "small":
        return SmallCNN(c_in)
    if kind == "resnet18":
        return ResNet18GN(c_in)
    raise ValueError(f"unknown image encoder {kind!r} (expected 'small' or 'resnet18')")


def crop_offsets(n: int, size: tuple[int, int], crop: tuple[int, int], generator: torch.Generator | None) -> Tensor:
    """``(n, 2)`` long (top, left) of random ``crop``-sized windows in ``size`` frames."""
    hi = torch.tensor([size[0] - crop[0] + 1, size[1] - crop[1] + 1])
    return (torch.rand(n, 2, generator=generator) * hi).long().clamp(max=hi - 1)


def crop_frames(x: Tensor, crop: tuple[int, int], offsets: Tensor | None) -> Tensor:
    """``x (N, H, W, C)`` -> ``(N, h, w, C)``: each frame at its own ``offsets`` row
    ``(top, left)``, or all at the centre when ``offsets`` is None."""
    n, H, W = x.shape[:3]
    h, w = crop
    if (h, w) == (H, W):
        return x
    if offsets is None:
        top, left = (H - h) // 2, (W - w) // 2
        return x[:, top : top + h, left : left + w]
    offsets = offsets.to(x.device)
    rows = offsets[:, :1] + torch.arange(h, device=x.device)  # (N, h)
    cols = offsets[:, 1:] + torch.arange(w, device=x.device)  # (N, w)
    return x[torch.arange(n, device=x.device)[:, None, None], rows[:, :, None], cols[:, None, :]]


class CameraEncoder(nn.Module):
    """One camera: ``(N, H, W, C)`` raw frames -> ``(N, D)``."""

    def __init__(self, kind: str, channels: int, feature_dim: int, depth: bool, depth_max_mm: float):
        super().__init__()
        self.backbone = build_backbone(kind, channels)
        self.pool = SpatialSoftmax(self.backbone.out_channels, feature_dim // 2)
        self.depth = depth
        self.depth_max_mm = float(depth_max_mm)

    def normalize(self, x: Tensor) -> Tensor:
        """Raw ``(N, h, w, C)`` -> float ``(N, C, h, w)`` in ``[-1, 1]``."""
        x = x.permute(0, 3, 1, 2).float()
        if self.depth:
            return x.clamp(0.0, self.depth_max_mm) * (2.0 / self.depth_max_mm) - 1.0
        return x * (1.0 / 127.5) - 1.0

    def forward(self, frames: Tensor) -> Tensor:
        return self.pool(self.backbone(self.normalize(frames)))


class ImageEncoder(nn.Module):
    """Every camera of ``cfg``: ``{key: (N, H, W, C)}`` -> ``(N, n_cameras * D)``, cameras in
    ``cfg.image_keys`` order."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.keys = list(cfg.image_keys)
        self.shapes = dict(zip(cfg.image_keys, cfg.image_shapes))
        self.crop = cfg.image_crop
        # key names hold no dots, but a ModuleDict key must not; index by position
        self.cameras = nn.ModuleList(
            CameraEncoder(cfg.image_encoder, shp[2], cfg.image_feature_dim, key.endswith("_depth"), cfg.depth_max_mm)
            for key, shp in zip(cfg.image_keys, cfg.image_shapes)
        )

    def forward(self, images: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """``generator`` only matters in training mode (the random crops' offsets)."""
        feats = []
        for key, cam in zip(self.keys, self.cameras):
            x = images[key]
            if self.crop is not None:
                offsets = crop_offsets(x.shape[0], x.shape[1:3], self.crop, generator) if self.training else None
                x = crop_frames(x, self.crop, offsets)
            feats.append(cam(x))
        return torch.cat(feats, dim=-1)

    def encode_windows(self, images: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """``{key: (B, T, H, W, C)}`` -> ``(B, T, n_cameras * D)`` (every frame encoded on its own)."""
        b, t = next(iter(images.values())).shape[:2]
        flat = {k: v.flatten(0, 1) for k, v in images.items()}
        return self(flat, generator).reshape(b, t, -1)


def frame_conditioning(
    encoder: "ImageEncoder | None",
    obs: Tensor,
    images: Mapping[str, Tensor] | None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Normalised state windows ``obs (B, T, C_o)`` and raw ``images {key: (B, T, H, W, C)}``
    -> per-frame conditioning ``(B, T, C_o + n_cameras * D)`` (``obs`` itself for a state policy)."""
    if encoder is None:
        return obs
    feats = encoder.encode_windows(images, generator)
    return torch.cat([obs, feats.to(obs.dtype)], dim=-1)
