"""Image encoders and visual policies in process: output shapes for one and two cameras,
normalisation and crops, config validation and serialisation, visual checkpoints (and a
corrupt one), and image sessions batched vs alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import CheckpointError, load_checkpoint, load_policy
from rnrdp.config import ConfigError, PolicyConfig
from rnrdp.model import count_parameters
from rnrdp.policy import build_model
from rnrdp.vision import ImageEncoder, SpatialSoftmax, crop_frames, crop_offsets, frame_conditioning
from rnrdp_server.testing import make_checkpoint

ONE = dict(image_keys=("front_rgb",), image_shapes=((40, 48, 3),))
TWO = dict(image_keys=("front_rgb", "wrist_depth"), image_shapes=((40, 48, 3), (32, 32, 1)))


def cfg(**kw) -> PolicyConfig:
    base = dict(kind="rnrdp", obs_dim=5, action_dim=3, buffer_size=8, down_dims=(16, 32, 64), step_embed_dim=16)
    return PolicyConfig(**{**base, **kw})


def batch_frames(c: PolicyConfig, n: int, seed: int = 0, lead: tuple[int, ...] = ()) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shp in zip(c.image_keys, c.image_shapes):
        hi = 256 if k.endswith("_rgb") else 3000
        out[k] = torch.randint(0, hi, (*lead, n, *shp), generator=g, dtype=torch.int32).to(
            torch.uint8 if k.endswith("_rgb") else torch.int32
        )
    return out


@pytest.mark.parametrize("encoder", ["small", "resnet18"])
@pytest.mark.parametrize("cams", [ONE, TWO], ids=["one camera", "two cameras"])
def test_encoder_output_shapes(encoder, cams):
    c = cfg(image_encoder=encoder, image_feature_dim=32, **cams)
    enc = ImageEncoder(c).eval()
    n = len(c.image_keys)
    with torch.no_grad():
        assert enc(batch_frames(c, 3)).shape == (3, n * 32)
        # windows: (B, T, H, W, C) per camera -> (B, T, n * D)
        assert enc.encode_windows(batch_frames(c, 2, lead=(4,))).shape == (4, 2, n * 32)
    assert c.frame_dim == 5 + n * 32


def test_resnet18_is_resnet18_sized_and_the_small_cnn_fits_the_budget():
    c = cfg(image_encoder="resnet18", **ONE)
    n_res = count_parameters(ImageEncoder(c))
    assert 11.0e6 < n_res < 11.5e6  # ResNet-18's 11.2 M conv parameters (+ the keypoint head)
    n_small = count_parameters(ImageEncoder(c.replace(image_encoder="small")))
    assert n_small * 4 < 1e6  # well under a MB in fp32


def test_spatial_softmax_finds_the_bright_spot():
    pool = SpatialSoftmax(1, 1)
    with torch.no_grad():
        pool.proj.weight.fill_(50.0)
        pool.proj.bias.zero_()
    x = torch.zeros(1, 1, 9, 9)
    x[0, 0, 0, 8] = 1.0  # top row, right column
    xy = pool(x)[0]
    assert xy[0] > 0.95 and xy[1] < -0.95


def test_normalisation_maps_rgb_and_depth_to_minus_one_one():
    c = cfg(**TWO)
    enc = ImageEncoder(c)
    rgb, depth = enc.cameras
    assert rgb.normalize(torch.tensor([[[[0, 255, 128]]]], dtype=torch.uint8)).flatten().tolist() == pytest.approx(
        [-1.0, 1.0, 128 / 127.5 - 1], abs=1e-6
    )
    d = depth.normalize(torch.tensor([[[[0]], [[1000]], [[60000]]]], dtype=torch.int32)).flatten()
    assert d.tolist() == pytest.approx([-1.0, 0.0, 1.0])  # clipped at depth_max_mm = 2000


def test_crops_random_in_training_centre_at_inference():
    x = torch.arange(2 * 10 * 12, dtype=torch.int32).reshape(2, 10, 12, 1)
    centre = crop_frames(x, (8, 8), None)
    assert torch.equal(centre, x[:, 1:9, 2:10])
    off = torch.tensor([[0, 0], [2, 4]])
    got = crop_frames(x, (8, 8), off)
    assert torch.equal(got[0], x[0, 0:8, 0:8]) and torch.equal(got[1], x[1, 2:10, 4:12])
    offs = crop_offsets(500, (10, 12), (8, 8), torch.Generator().manual_seed(0))
    assert offs[:, 0].min() == 0 and offs[:, 0].max() == 2 and offs[:, 1].max() == 4
    c = cfg(image_crop=(32, 40), **ONE)
    enc = ImageEncoder(c)
    fr = batch_frames(c, 4)
    with torch.no_grad():
        enc.eval()
        assert torch.equal(enc(fr), enc(fr))  # centre crop: deterministic
        enc.train()
        a = enc(fr, torch.Generator().manual_seed(1))
        b = enc(fr, torch.Generator().manual_seed(2))
    assert not torch.allclose(a, b)


def test_frame_conditioning_concatenates_state_then_cameras():
    c = cfg(image_feature_dim=8, **TWO)
    enc = ImageEncoder(c).eval()
    obs = torch.randn(3, 2, 5)
    with torch.no_grad():
        out = frame_conditioning(enc, obs, batch_frames(c, 2, lead=(3,)))
    assert out.shape == (3, 2, 5 + 16) and torch.equal(out[..., :5], obs)
    assert frame_conditioning(None, obs, None) is obs


def test_config_validation_names_the_offending_values():
    bad = [
        (dict(image_keys=("front",), image_shapes=((8, 8, 3),)), "'front'"),
        (dict(image_keys=("a_rgb",), image_shapes=()), "one (H, W, C) per image key"),
        (dict(image_keys=("a_rgb",), image_shapes=((8, 8, 1),)), "image_shapes['a_rgb']=(8, 8, 1)"),
        (dict(image_keys=("a_depth",), image_shapes=((8, 8, 3),)), "(expected (H, W, 1)"),
        (dict(image_keys=("a_rgb", "a_rgb"), image_shapes=((8, 8, 3),) * 2), "distinct"),
        (dict(image_encoder="vit", **ONE), "image_encoder='vit'"),
        (dict(image_crop=(41, 8), **ONE), "image_crop=(41, 8) is larger"),
        (dict(image_feature_dim=7, **ONE), "image_feature_dim=7"),
        (dict(depth_max_mm=0, **ONE), "depth_max_mm=0"),
    ]
    for kw, needle in bad:
        with pytest.raises(ConfigError) as ei:
            cfg(**kw)
        assert needle in str(ei.value), (kw, str(ei.value))


def test_state_config_dict_is_unchanged_and_visual_round_trips():
    state = cfg()
    d = state.to_dict()
    assert not any(k.startswith("image") or k == "depth_max_mm" for k in d)  # old readers still load it
    assert PolicyConfig.from_dict(d) == state and not state.is_visual and state.frame_dim == 5
    vis = cfg(image_crop=(32, 32), **TWO)
    back = PolicyConfig.from_dict(json.loads(vis.to_json()))  # JSON lists back to tuples
    assert back == vis and back.image_shapes == ((40, 48, 3), (32, 32, 1)) and back.image_crop == (32, 32)
    with pytest.raises(Exception):
        vis.image_keys = ()  # frozen


def test_visual_checkpoint_saves_and_loads(tmp_path):
    p = make_checkpoint(tmp_path / "v.pt", "rnrdp", obs_dim=5, action_dim=3, image_crop=(32, 32),
                        image_encoder="small", **TWO)
    ck = load_checkpoint(p)
    assert ck.config.image_keys == TWO["image_keys"] and ck.config.image_crop == (32, 32)
    assert any(k.startswith("obs_encoder.") for k in ck.weights)
    pol = load_policy(p)
    again = load_policy(p)
    fr = {"state": torch.randn(1, 5), **batch_frames(ck.config, 1)}
    a1, _ = pol.act(pol.new_state(3), fr)
    a2, _ = again.act(again.new_state(3), fr)
    assert torch.equal(a1, a2)  # the file rebuilds the same network, encoder included


def test_corrupt_and_mismatched_visual_checkpoints_fail_cleanly(tmp_path):
    p = make_checkpoint(tmp_path / "v.pt", "dp", obs_dim=5, action_dim=3, **ONE)
    data = (tmp_path / "v.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable rnrdp checkpoint"):
        load_checkpoint(tmp_path / "trunc.pt")
    # encoder weights dropped: the config says cameras, the weights do not fit
    raw = torch.load(p, weights_only=True)
    raw["weights"] = {k: v for k, v in raw["weights"].items() if not k.startswith("obs_encoder.")}
    torch.save(raw, tmp_path / "noenc.pt")
    with pytest.raises(CheckpointError, match="weights do not fit the config"):
        load_policy(tmp_path / "noenc.pt")
    # a bad image field in the stored config is named
    raw = torch.load(p, weights_only=True)
    c = json.loads(raw["config"])
    c["image_shapes"] = [[40, 48, 4]]
    raw["config"] = json.dumps(c)
    torch.save(raw, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match=r"image_shapes\['front_rgb'\]"):
        load_checkpoint(tmp_path / "badcfg.pt")


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_image_sessions_stacked_act_as_each_alone(tmp_path, kind):
    p = make_checkpoint(tmp_path / "v.pt", kind, obs_dim=5, action_dim=3, image_crop=(28, 30), **TWO)
    pol = load_policy(p, **({"sampler": "ddim", "num_inference_steps": 4} if kind == "dp" else {}))
    c = pol.cfg
    seeds, steps = [4, 5, 6], 10
    rng = np.random.default_rng(0)
    obs = [torch.from_numpy(rng.uniform(-2, 2, (3, 5)).astype(np.float32)) for _ in range(steps)]
    imgs = [batch_frames(c, 3, seed=t) for t in range(steps)]
    together = pol.new_state(seeds)
    got = torch.stack([pol.act(together, {"state": obs[t], **imgs[t]})[0] for t in range(steps)], 1)
    assert together.obs.shape == (3, c.obs_horizon, c.frame_dim)
    for i, s in enumerate(seeds):
        alone = pol.new_state(s)
        want = torch.stack(
            [pol.act(alone, {"state": obs[t][i : i + 1], **{k: v[i : i + 1] for k, v in imgs[t].items()}})[0][0]
             for t in range(steps)]
        )
        torch.testing.assert_close(got[i], want, rtol=1e-4, atol=1e-5)
    # snapshots round-trip like a state policy's
    back = type(together).from_tensors(together.to_tensors())
    assert all(torch.equal(a, b) for a, b in zip(back.split()[0].to_tensors().values(), together.split()[0].to_tensors().values()))


def test_observe_refuses_missing_or_misshapen_frames(tmp_path):
    pol = load_policy(make_checkpoint(tmp_path / "v.pt", "rnrdp", obs_dim=5, action_dim=3, **TWO))
    st = pol.new_state(0)
    fr = batch_frames(pol.cfg, 1)
    with pytest.raises(ValueError, match="obs needs images"):
        pol.observe(st, {"state": torch.zeros(1, 5), "front_rgb": fr["front_rgb"]})
    with pytest.raises(ValueError, match=r"obs\['front_rgb'\] must have shape \(1, 40, 48, 3\)"):
        pol.observe(st, {"state": torch.zeros(1, 5), "front_rgb": fr["front_rgb"][:, :20], "wrist_depth": fr["wrist_depth"]})
    assert not bool(st.has_obs[0])


def test_the_encoder_is_a_submodule_of_a_visual_model_only():
    assert not hasattr(build_model(cfg()), "obs_encoder")
    m = build_model(cfg(**ONE))
    assert isinstance(m.obs_encoder, ImageEncoder)


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_bf16_serving_check_runs_on_a_visual_policy(tmp_path, kind):
    """rnrdp.precision's check feeds frames too, and the network's conditioning is frame_dim wide."""
    from rnrdp.precision import apply_precision, example_inputs

    p = make_checkpoint(tmp_path / "v.pt", kind, obs_dim=5, action_dim=3, **TWO)
    pol = load_policy(p, **({"sampler": "ddim", "num_inference_steps": 2} if kind == "dp" else {}))
    assert example_inputs(pol, 2)[2].shape == (2, pol.cfg.obs_horizon * pol.cfg.frame_dim)
    info = apply_precision(pol, "bf16", max_batch=4)
    assert info.check is not None and info.check["acts"] >= 1
    a, _ = pol.act(pol.new_state(0), {"state": torch.zeros(1, 5), **batch_frames(pol.cfg, 1)})
    assert torch.isfinite(a).all()
