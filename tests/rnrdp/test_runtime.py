"""``rnrdp.runtime``: the network exported to ONNX and run by OpenVINO / ONNX Runtime gives
torch's outputs and actions, its exports are cached by the weights' digest, a damaged cache
is exported again, and a runtime that fails the check is not used."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import torch

from rnrdp import runtime
from rnrdp.precision import example_inputs
from rnrdp.runtime import RuntimeNet, RuntimeUnavailable, apply_runtime, cache_dir_for, runtime_net, weights_digest

CFG = {"rnrdp": dict(buffer_size=8), "dp": dict(pred_horizon=8, action_horizon=4)}
KW = {"rnrdp": {}, "dp": dict(sampler="ddim", num_inference_steps=4)}
BACKENDS = ["openvino", "onnxruntime"]


def _actions(pol, seeds, obs):
    st = pol.new_state(seeds)
    with torch.inference_mode():
        return torch.stack([pol.act(st, o)[0] for o in obs], 1)


@pytest.mark.parametrize("rt", BACKENDS)
@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_outputs_match_torch_at_any_batch_and_level_layout(policy_factory, tmp_path, kind, rt):
    p = policy_factory(kind, cfg=CFG[kind], seed=1, **KW[kind])
    net, files, wrote = runtime_net(p, rt, tmp_path)
    assert wrote and all(Path(f).is_file() for f in files) and len(files) == (2 if kind == "rnrdp" else 1)
    with torch.inference_mode():
        for b in (1, 3, 17):
            x, lv, o = example_inputs(p, b, seed=b)  # per-row levels: the general export
            torch.testing.assert_close(net(x, lv, o), p.model(x, lv, o), rtol=1e-4, atol=1e-5)
            shared = torch.arange(p.net_length)[None]  # the relay's labels: the fixed export for RNR-DP
            torch.testing.assert_close(net(x, shared, o), p.model(x, shared, o), rtol=1e-4, atol=1e-5)


def test_the_relay_labels_go_through_the_fixed_export(policy_factory, tmp_path):
    p = policy_factory("rnrdp", cfg=CFG["rnrdp"])
    net, _, _ = runtime_net(p, "openvino", tmp_path)
    calls = []
    for name in ("general", "fixed"):
        inner = getattr(net, name)
        setattr(net, name, lambda feed, inner=inner, name=name: calls.append((name, sorted(feed))) or inner(feed))
    x, lv, o = example_inputs(p, 2)
    net(x, torch.arange(8)[None], o)
    net(x, torch.arange(8)[None].expand(2, 8), o)  # per-row, even if equal: the general one
    net(x, torch.arange(8).flip(0)[None], o)
    assert calls == [("fixed", ["obs_cond", "sample"]), ("general", ["levels", "obs_cond", "sample"]),
                     ("general", ["levels", "obs_cond", "sample"])]


@pytest.mark.parametrize("rt", BACKENDS)
@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_applied_runtime_acts_like_torch_and_passes_its_check(policy_factory, tmp_path, kind, rt):
    ref = policy_factory(kind, cfg=CFG[kind], seed=2, **KW[kind])
    p = policy_factory(kind, cfg=CFG[kind], seed=2, **KW[kind])
    assert p.compile_for_inference()
    info = apply_runtime(p, rt, cache_dir=tmp_path)
    assert info.runtime == rt and isinstance(p.net, RuntimeNet), info
    assert 0 <= info.check["max_rel"] <= runtime.TOLERANCE and info.check["tolerance_rel"] == runtime.TOLERANCE
    obs = torch.randn(12, 4, 5, generator=torch.Generator().manual_seed(0)) * 2
    want, got = _actions(ref, [0, 1, 2, 3], obs), _actions(p, [0, 1, 2, 3], obs)
    span = 2.0 / p.action_normalizer.scale
    assert ((got - want).abs() / span).max() < 1e-4
    alone = _actions(p, [2], obs[:, 2:3])  # batch independence: a session alone acts as in the batch
    torch.testing.assert_close(alone[0], got[2], rtol=0, atol=1e-5)


def test_exports_are_cached_by_the_weights_digest(policy_factory, tmp_path):
    a = policy_factory("rnrdp", cfg=CFG["rnrdp"], seed=0)
    _, files, wrote = runtime_net(a, "openvino", tmp_path)
    assert wrote and all(Path(f).name.startswith(weights_digest(a.model)[:20]) for f in files)
    stamps = [Path(f).stat().st_mtime_ns for f in files]
    again = policy_factory("rnrdp", cfg=CFG["rnrdp"], seed=0)  # the same weights: read, not exported
    _, files2, wrote2 = runtime_net(again, "onnxruntime", tmp_path)
    assert files2 == files and not wrote2 and [Path(f).stat().st_mtime_ns for f in files] == stamps
    other = policy_factory("rnrdp", cfg=CFG["rnrdp"], seed=5)  # other weights: their own files
    _, files3, wrote3 = runtime_net(other, "openvino", tmp_path)
    assert wrote3 and set(files3).isdisjoint(files) and len(list(tmp_path.glob("*.onnx"))) == 4


def test_a_damaged_cached_export_is_exported_again(policy_factory, tmp_path, caplog):
    p = policy_factory("dp", cfg=CFG["dp"], **KW["dp"])
    _, (f,), _ = runtime_net(p, "openvino", tmp_path)
    Path(f).write_bytes(Path(f).read_bytes()[:1000])  # truncated
    with caplog.at_level("WARNING", logger="rnrdp.runtime"):
        net, (f2,), wrote = runtime_net(p, "openvino", tmp_path)
    assert f2 == f and wrote and "is unreadable" in caplog.text and f in caplog.text
    x = example_inputs(p, 2)
    with torch.inference_mode():
        torch.testing.assert_close(net(*x), p.model(*x), rtol=1e-4, atol=1e-5)
    assert not list(tmp_path.glob(".*.tmp"))  # the export's temporary file is gone


def test_a_runtime_that_fails_the_check_is_not_used(policy_factory, tmp_path):
    p = policy_factory("rnrdp", cfg=CFG["rnrdp"])
    before = p.net
    info = apply_runtime(p, "openvino", cache_dir=tmp_path, tolerance=0.0)  # no runtime meets a zero gap
    assert info.runtime == "torch" and p.net is before
    assert info.check["max_rel"] > 0 and "openvino check failed" in info.note and "serving torch" in info.note


def test_torch_is_a_no_op_and_bad_names_and_devices_are_refused(policy_factory, tmp_path):
    p = policy_factory("rnrdp", cfg=CFG["rnrdp"])
    before = p.net
    assert apply_runtime(p, "torch").as_dict()["runtime"] == "torch" and p.net is before
    with pytest.raises(ValueError, match="one of torch, openvino, onnxruntime"):
        apply_runtime(p, "tensorrt")
    p.device = torch.device("meta")  # only the device is read before refusing
    with pytest.raises(RuntimeUnavailable, match="runs on the CPU"):
        runtime_net(p, "openvino", tmp_path)


def test_concurrent_forwards_each_get_a_model_and_compute_what_the_first_does(policy_factory, tmp_path):
    p = policy_factory("dp", cfg=CFG["dp"], **KW["dp"])
    net, _, _ = runtime_net(p, "openvino", tmp_path)
    inputs = [example_inputs(p, 2 + i, seed=i) for i in range(4)]
    with torch.inference_mode():
        want = [p.model(*x) for x in inputs]
    first = [net(*x) for x in inputs]  # this thread's model: the one compiled at load
    got, errors = [None] * 4, []

    def work(i):
        try:
            for _ in range(20):
                got[i] = net(*inputs[i])
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    ts = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors
    for g, f, w in zip(got, first, want):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-5)
        assert torch.equal(g, f)  # bit for bit what the model compiled at load computes
    assert 1 < net.general.compiled_models <= 4  # one per forward running at once, not per call


def test_cache_dir_is_next_to_the_checkpoint_else_the_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RNRDP_RUNTIME_CACHE", str(tmp_path / "user"))
    folder = tmp_path / "relocate"
    folder.mkdir()
    assert cache_dir_for(folder) == folder / "runtime"
    f = tmp_path / "door.pt"
    f.write_bytes(b"x")
    assert cache_dir_for(f) == tmp_path / "door.pt.runtime"
    assert cache_dir_for(tmp_path / "relocate.pt") == folder / "runtime"  # X.pt that moved to X/
    blocker = tmp_path / "blocker"  # a file where the cache's parent folder would be: unwritable even for root
    blocker.write_bytes(b"")
    assert cache_dir_for(blocker / "x.pt") == tmp_path / "user"
    assert cache_dir_for(None) == tmp_path / "user"



def test_an_unwritable_cache_is_one_clear_error(policy_factory, tmp_path):
    p = policy_factory("dp", cfg=CFG["dp"], **KW["dp"])
    blocker = tmp_path / "blocker"  # a file where the cache folder would be: unwritable even for root
    blocker.write_bytes(b"")
    with pytest.raises(RuntimeUnavailable, match="cannot write the runtime cache .*set RNRDP_RUNTIME_CACHE"):
        apply_runtime(p, "openvino", cache_dir=blocker / "cache")
    assert not isinstance(p.net, RuntimeNet)


def test_every_load_passes_the_check_the_same_way(policy_factory, tmp_path):
    """The export and its compile are deterministic: repeated loads of one network all pass,
    with the same float32-rounding gap (two OpenVINO streams once failed some loads at 0.5%)."""
    gaps = []
    for _ in range(3):
        p = policy_factory("rnrdp", cfg=CFG["rnrdp"], seed=4)
        info = apply_runtime(p, "openvino", cache_dir=tmp_path)
        assert info.runtime == "openvino", info.note
        gaps.append(info.check["max_rel"])
    assert max(gaps) < 1e-5 and len(set(gaps)) == 1, gaps
