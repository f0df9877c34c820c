"""MinMaxNormalizer: the range floor, round trips, constant dims, and pre-floor state dicts."""

import json
from pathlib import Path

import pytest
import torch

from rnrdp.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from rnrdp.config import PolicyConfig
from rnrdp.normalizer import DEFAULT_MIN_RANGE, MinMaxNormalizer
from rnrdp.policy import build_model

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "stackcube-rnrdp"  # trained before the floor


def _old_scale_offset(low, high):
    """The normaliser's arithmetic before the floor existed, verbatim."""
    span = high - low
    scale = torch.where(span > 1e-4, 2.0 / span.clamp(min=1e-4), torch.ones_like(span))
    offset = torch.where(span > 1e-4, -1.0 - low * scale, -low)
    return scale, offset


def _data(n=500, seed=0):
    """Columns: a wide dim (span ~2), Relocate's obs dim 5 (span 6.9e-4), a 0.01 span, a span
    below the old 1e-4 threshold, and an exactly constant dim."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 5, generator=g)
    cols = [u[:, 0] * 2 - 1, 0.3 + u[:, 1] * 6.9e-4, -0.5 + u[:, 2] * 0.01, 1.0 + u[:, 3] * 5e-5, torch.full((n,), 0.7)]
    d = torch.stack(cols, 1)
    d[0, 1:4] = torch.tensor([0.3, -0.5, 1.0])  # pin the extremes so the spans are what the names say
    d[1, 1:4] = torch.tensor([0.3 + 6.9e-4, -0.49, 1.0 + 5e-5])
    return d


def test_tiny_spans_are_widened_to_the_floor_about_their_midpoint():
    d = _data()
    n = MinMaxNormalizer.fit(d, min_range=0.02)
    assert n.min_range == 0.02
    assert n.floored.tolist() == [False, True, True, True, True]
    y = n.normalize(d)
    assert y.abs().max() <= 1.0 + 1e-6
    # a floored dim uses [mid - m/2, mid + m/2], so its data fills +-span/m of [-1, 1]
    span = d.max(0).values - d.min(0).values
    torch.testing.assert_close(y[:, 1:4].amax(0), span[1:4] / 0.02, rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(y[:, 1:4].amin(0), -span[1:4] / 0.02, rtol=1e-3, atol=1e-4)
    mid = (d.max(0).values + d.min(0).values) / 2
    ends = n.unnormalize(torch.tensor([[-1.0] * 5, [1.0] * 5]))
    torch.testing.assert_close(ends[:, 1:4], torch.stack([mid[1:4] - 0.01, mid[1:4] + 0.01]), rtol=0, atol=1e-6)
    # amplification is bounded by 2 / m: the Relocate case, a 1e-3 wobble off the demo range
    wobble = n.normalize(d[:1] + torch.tensor([0, 1e-3, 0, 0, 0])) - n.normalize(d[:1])
    assert float(wobble[0, 1]) == pytest.approx(1e-3 * 2 / 0.02, rel=1e-3)
    old = MinMaxNormalizer.fit(d, min_range=None)
    assert float((old.normalize(d[:1] + torch.tensor([0, 1e-3, 0, 0, 0])) - old.normalize(d[:1]))[0, 1]) > 2.5


def test_wide_dims_are_bit_identical_to_the_unfloored_normaliser():
    d = _data()
    floored, old = MinMaxNormalizer.fit(d, min_range=0.02), MinMaxNormalizer.fit(d, min_range=None)
    x = torch.randn(64, 5)
    assert torch.equal(floored.normalize(x)[:, 0], old.normalize(x)[:, 0])
    assert torch.equal(floored.unnormalize(x)[:, 0], old.unnormalize(x)[:, 0])


@pytest.mark.parametrize("min_range", [None, 0.02, 0.5])
def test_round_trip(min_range):
    d = _data()
    n = MinMaxNormalizer.fit(d, min_range=min_range)
    torch.testing.assert_close(n.unnormalize(n.normalize(d)), d, rtol=0, atol=2e-6)
    y = torch.rand(100, 5) * 2 - 1
    torch.testing.assert_close(n.normalize(n.unnormalize(y)), y, rtol=0, atol=1e-4)


@pytest.mark.parametrize("min_range", [None, 0.02, 0.03, 1e-3])
def test_constant_dims_map_to_zero_and_back_exactly(min_range):
    consts = torch.randn(2000) * 3
    n = MinMaxNormalizer(low=consts, high=consts.clone(), min_range=min_range)
    y = n.normalize(consts[None])
    assert torch.equal(y, torch.zeros_like(y))
    assert torch.equal(n.unnormalize(torch.zeros(1, 2000)), consts[None])
    # and with a floor, the constant dim's scale is within a factor 2 below the floor's
    if min_range is not None:
        assert bool(((n.scale <= 2 / min_range) & (n.scale > 1 / min_range)).all())


def test_default_fit_uses_the_default_floor():
    assert MinMaxNormalizer.fit(_data()).min_range == DEFAULT_MIN_RANGE == 0.02


def test_actions_in_unit_range_stay_in_unit_range():
    """An action dim that barely moves near a joint limit of [-1, 1] is widened; the data still
    maps inside [-1, 1], and the clipped network range comes back within min_range / 2."""
    a = torch.rand(300, 3) * 2 - 1
    a[:, 1] = 0.999 + torch.rand(300) * 1e-3
    n = MinMaxNormalizer.fit(a)
    assert n.normalize(a).abs().max() <= 1.0 + 1e-6
    back = n.unnormalize(torch.tensor([[1.0, 1.0, 1.0]]))
    assert float(back[0, 1]) <= 1.0 + 0.01 + 1e-6


def test_legacy_state_dict_loads_and_behaves_exactly_as_before():
    d = _data()
    low, high = d.min(0).values, d.max(0).values
    n = MinMaxNormalizer.from_state_dict({"low": low, "high": high})  # what old checkpoints hold
    assert n.min_range is None
    scale, offset = _old_scale_offset(low, high)
    assert torch.equal(n.scale, scale) and torch.equal(n.offset, offset)
    x = torch.randn(50, 5)
    assert torch.equal(n.normalize(x), x * scale + offset)
    assert torch.equal(n.unnormalize(x), (x - offset) / scale)
    assert set(n.state_dict()) == {"low", "high"}  # written back the way it came
    assert n.to("cpu").min_range is None


def test_state_dict_round_trip_keeps_the_floor():
    n = MinMaxNormalizer.fit(_data(), min_range=0.02)
    sd = n.state_dict()
    assert float(sd["min_range"]) == 0.02
    back = MinMaxNormalizer.from_state_dict(sd)
    assert back.min_range == 0.02
    assert torch.equal(back.scale, n.scale) and torch.equal(back.offset, n.offset)
    assert n.to("cpu").min_range == 0.02


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf")])
def test_bad_floor_is_refused(bad):
    with pytest.raises(ValueError, match="min_range"):
        MinMaxNormalizer.fit(_data(), min_range=bad)


def _ckpt(obs_n, act_n):
    cfg = PolicyConfig(kind="rnrdp", obs_dim=5, action_dim=5, buffer_size=6, down_dims=(16, 32, 64), step_embed_dim=16)
    torch.manual_seed(0)
    return Checkpoint(cfg, build_model(cfg).state_dict(), obs_n, act_n, {})


def test_checkpoint_versions(tmp_path):
    """Unfloored stats still write a version-1 file (readable by old code); floored stats write
    version 2, which old readers refuse instead of misreading; both load here."""
    d = _data()
    for floor, version in [(None, 1), (0.02, 2)]:
        n = MinMaxNormalizer.fit(d, min_range=floor)
        path = tmp_path / f"v{version}.pt"
        save_checkpoint(path, _ckpt(n, n))
        assert torch.load(path, weights_only=True)["version"] == version
        ck = load_checkpoint(path)
        assert ck.obs_normalizer.min_range == floor and ck.action_normalizer.min_range == floor
        assert torch.equal(ck.obs_normalizer.normalize(d), n.normalize(d))


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped checkpoint")
def test_shipped_pre_floor_checkpoint_loads_without_a_floor():
    raw = json.loads((SHIPPED / "config.json").read_text())
    assert raw["version"] == 1  # no floor: the version every reader knows
    ck = load_checkpoint(SHIPPED)
    for key, n in [("obs_normalizer", ck.obs_normalizer), ("action_normalizer", ck.action_normalizer)]:
        assert raw[key]["min_range"] is None and raw[key]["dtype"] == "float32"
        assert n.min_range is None
        low, high = (torch.tensor(raw[key][k], dtype=torch.float32) for k in ("low", "high"))
        scale, offset = _old_scale_offset(low, high)
        assert torch.equal(n.scale, scale) and torch.equal(n.offset, offset)
