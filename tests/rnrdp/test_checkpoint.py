"""Checkpoint round trip and rejection of bad files."""

import json
import os
import pickle
import re

import pytest
import torch

from rnrdp.checkpoint import Checkpoint, CheckpointError, build_policy, load_checkpoint, load_policy, save_checkpoint
from rnrdp.config import PolicyConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model


def _ckpt(kind="rnrdp"):
    cfg = PolicyConfig.for_task("Relocate", kind, buffer_size=6, down_dims=(16, 32, 64), step_embed_dim=16)
    torch.manual_seed(0)
    model = build_model(cfg)
    on = MinMaxNormalizer(-torch.ones(39), torch.ones(39))
    an = MinMaxNormalizer(-torch.ones(30) * 2, torch.ones(30) * 2)
    return Checkpoint(cfg, model.state_dict(), on, an, {"data_sha256": "abc", "iterations": 3, "final_loss": 0.5})


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_round_trip_gives_identical_actions(tmp_path, kind):
    ck = _ckpt(kind)
    path = tmp_path / "m.pt"
    save_checkpoint(path, ck)
    back = load_checkpoint(path)
    assert back.config == ck.config
    assert back.provenance == ck.provenance
    assert back.config.env_id == "AdroitHandRelocate-v1" and back.config.obs_dim == 39
    for k, v in ck.weights.items():
        assert torch.equal(v, back.weights[k])
    kw = {} if kind == "rnrdp" else {"sampler": "ddim", "num_inference_steps": 2}
    p1, p2 = build_policy(ck, **kw), load_policy(path, **kw)
    obs = torch.randn(1, 39)
    s1, s2 = p1.new_state(4), p2.new_state(4)
    torch.testing.assert_close(p1.act(s1, obs)[0], p2.act(s2, obs)[0])


def test_truncated_file_is_rejected(tmp_path):
    path = tmp_path / "m.pt"
    save_checkpoint(path, _ckpt())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="m.pt: not a readable rnrdp checkpoint"):
        load_checkpoint(path)


def test_garbage_and_missing_files_are_rejected(tmp_path):
    path = tmp_path / "garbage.pt"
    path.write_bytes(b"\x00\x01not a checkpoint" * 100)
    with pytest.raises(CheckpointError, match="garbage.pt"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


class Evil:
    def __reduce__(self):
        return (exec, ("import os; os.environ['RNRDP_PWNED'] = '1'",))


def test_pickled_code_is_never_executed(tmp_path, monkeypatch):
    monkeypatch.delenv("RNRDP_PWNED", raising=False)
    path = tmp_path / "evil.pt"
    torch.save({"format": "rnrdp-checkpoint", "payload": Evil()}, path)
    with pytest.raises(CheckpointError, match="non-tensor objects"):
        load_checkpoint(path)
    path.write_bytes(pickle.dumps(Evil()))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)
    import os
    assert "RNRDP_PWNED" not in os.environ


def test_foreign_torch_file_is_rejected(tmp_path):
    path = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, path)
    with pytest.raises(CheckpointError, match="not an rnrdp checkpoint"):
        load_checkpoint(path)


def test_weights_that_do_not_fit_the_config_are_rejected(tmp_path):
    ck = _ckpt()
    bad = Checkpoint(ck.config.replace(down_dims=(32, 64, 128)), ck.weights, ck.obs_normalizer, ck.action_normalizer, {})
    path = tmp_path / "mismatch.pt"
    save_checkpoint(path, bad)
    with pytest.raises(CheckpointError, match="weights do not fit the config"):
        load_policy(path)


def test_bad_config_values_are_named():
    from rnrdp.config import ConfigError
    with pytest.raises(ConfigError, match=r"buffer_size=0.*action_dim=-1|action_dim=-1.*buffer_size=0"):
        PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=-1, buffer_size=0)
    with pytest.raises(ConfigError, match="pred_horizon=8"):
        PolicyConfig(kind="dp", obs_dim=3, action_dim=2, pred_horizon=8, action_horizon=8)


# --- the folder form: model.safetensors + config.json + provenance.json (issue 29) ---

def _lockstep(p1, p2, obs_dim: int, steps: int = 4) -> None:
    """Both policies act on the same observations from the same seed: bit-identical actions."""
    g = torch.Generator().manual_seed(7)
    s1, s2 = p1.new_state(3), p2.new_state(3)
    for _ in range(steps):
        obs = torch.randn(1, obs_dim, generator=g)
        a1, a2 = p1.act(s1, obs)[0], p2.act(s2, obs)[0]
        assert torch.equal(a1, a2)


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_folder_round_trip_is_exact(tmp_path, kind):
    ck = _ckpt(kind)
    ck = Checkpoint(ck.config, ck.weights, MinMaxNormalizer.fit(torch.randn(50, 39)), ck.action_normalizer,
                    {**ck.provenance, "train_config": {"lr": 5e-4, "betas": [0.95, 0.999]}})
    save_checkpoint(tmp_path / "m", ck)
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["config.json", "model.safetensors", "provenance.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["m"]  # no temporary folder left beside it
    back = load_checkpoint(tmp_path / "m")
    assert back.config == ck.config and back.provenance == ck.provenance and back.path == str(tmp_path / "m")
    assert set(back.weights) == set(ck.weights) and all(torch.equal(v, back.weights[k]) for k, v in ck.weights.items())
    for a, b in ((back.obs_normalizer, ck.obs_normalizer), (back.action_normalizer, ck.action_normalizer)):
        assert torch.equal(a.low, b.low) and torch.equal(a.high, b.high) and a.min_range == b.min_range
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    assert cfg["training"] == {"lr": 5e-4, "betas": [0.95, 0.999]}  # the training config is config, not provenance
    assert "train_config" not in json.loads((tmp_path / "m" / "provenance.json").read_text())
    assert cfg["obs_normalizer"]["dtype"] == "float32" and len(cfg["obs_normalizer"]["low"]) == 39
    kw = {} if kind == "rnrdp" else {"sampler": "ddim", "num_inference_steps": 2}
    _lockstep(build_policy(ck, compile=False, **kw), load_policy(tmp_path / "m", compile=False, **kw), 39)


def test_the_path_picks_the_form(tmp_path):
    ck = _ckpt()
    save_checkpoint(tmp_path / "a.pt", ck)
    save_checkpoint(tmp_path / "b", ck)
    assert (tmp_path / "a.pt").is_file() and (tmp_path / "b").is_dir()
    (tmp_path / "c.pt").mkdir()  # an existing folder stays a folder, whatever its name
    save_checkpoint(tmp_path / "c.pt", ck)
    assert (tmp_path / "c.pt" / "model.safetensors").is_file()
    # a suffix-less file from before folders existed (an older run to resume) keeps its form
    save_checkpoint(tmp_path / "d.pt", ck)
    (tmp_path / "d.pt").rename(tmp_path / "d")
    save_checkpoint(tmp_path / "d", ck)
    assert (tmp_path / "d").is_file() and load_checkpoint(tmp_path / "d").config == ck.config


def test_a_folder_is_replaced_whole_and_only_if_it_is_a_checkpoint(tmp_path):
    a, b = _ckpt("rnrdp"), _ckpt("dp")
    save_checkpoint(tmp_path / "m", a)
    save_checkpoint(tmp_path / "m", b)
    assert load_checkpoint(tmp_path / "m").config.kind == "dp"
    assert [p.name for p in tmp_path.iterdir()] == ["m"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(CheckpointError, match=r"mine: holds files other than a checkpoint's \(notes.txt\); not replacing it"):
        save_checkpoint(tmp_path / "mine", a)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m", "mine"]


def test_where_no_atomic_swap_exists_the_folder_is_still_replaced_whole(tmp_path, monkeypatch):
    import rnrdp.checkpoint as checkpoint

    save_checkpoint(tmp_path / "m", _ckpt("rnrdp"))
    monkeypatch.setattr(checkpoint, "_exchange", lambda a, b: False)  # a platform without renameat2
    save_checkpoint(tmp_path / "m", _ckpt("dp"))
    assert load_checkpoint(tmp_path / "m").config.kind == "dp"
    assert [p.name for p in tmp_path.iterdir()] == ["m"]

def test_stats_json_cannot_hold_are_refused_before_anything_is_written(tmp_path):
    ck = _ckpt()
    low = ck.obs_normalizer.low.clone()
    low[3] = float("-inf")
    bad = Checkpoint(ck.config, ck.weights, MinMaxNormalizer(low, ck.obs_normalizer.high), ck.action_normalizer, {})
    with pytest.raises(CheckpointError, match=r"m: obs_normalizer.low holds non-finite values"):
        save_checkpoint(tmp_path / "m", bad)
    assert list(tmp_path.iterdir()) == []

def _folder(tmp_path, name="relocate", **kw):
    save_checkpoint(tmp_path / name, _ckpt(**kw))
    return tmp_path / name


def _edit_config(folder, edit):
    p = folder / "config.json"
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d))


def _one_line_error(path, match):
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert "\n" not in msg and re.search(match, msg), msg
    return msg


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["obs_normalizer"].update(low=d["obs_normalizer"]["low"][:38]),
     r"relocate/config.json: obs_normalizer.low has 38 values, the config's obs_dim is 39$"),
    (lambda d: d["action_normalizer"].update(high=[1.0] * 31),
     r"relocate/config.json: action_normalizer.high has 31 values, the config's action_dim is 30$"),
    (lambda d: d["obs_normalizer"].update(high=["1"] * 39), r"config.json: obs_normalizer.high must be a list of numbers"),
    (lambda d: d["obs_normalizer"].update(dtype="int8"), r"config.json: obs_normalizer.dtype 'int8' is not one of"),
    (lambda d: d["obs_normalizer"].update(min_range=-1), r"config.json: obs_normalizer.min_range: .*-1"),
    (lambda d: d["obs_normalizer"].pop("high"), r"config.json: obs_normalizer is missing \['high'\]"),
    (lambda d: d["policy"].update(buffer_size=0), r"config.json: bad policy config: .*buffer_size=0"),
    (lambda d: d["policy"].update(colour="red"), r"config.json: bad policy config: unknown PolicyConfig fields \['colour'\]"),
    (lambda d: d.update(version=9), r"config.json: checkpoint version 9 is not supported"),
    (lambda d: d.update(format="lerobot"), r"config.json: not an rnrdp checkpoint \(missing format='rnrdp-checkpoint'"),
    (lambda d: d.pop("weights"), r"config.json: checkpoint is missing keys \[.weights.\]"),
    (lambda d: d["weights"].update(sha256="0" * 64), r"model.safetensors: sha256 .* differs from config.json's weights.sha256"),
], ids=["obs-dims", "action-dims", "not-numbers", "dtype", "min-range", "no-high", "policy-value",
        "policy-field", "version", "format", "no-weights", "digest"])
def test_a_bad_config_json_names_the_file_and_field(tmp_path, edit, match):
    folder = _folder(tmp_path)
    _edit_config(folder, edit)
    _one_line_error(folder, match)


def test_missing_or_unreadable_folder_files_are_named(tmp_path):
    folder = _folder(tmp_path)
    (folder / "provenance.json").write_text("[1, 2]")
    _one_line_error(folder, r"provenance.json: expected a JSON object, got list")
    (folder / "provenance.json").unlink()
    _one_line_error(folder, r"relocate/provenance.json: missing \(a checkpoint folder holds model.safetensors, config.json")
    (folder / "config.json").write_text("{not json")
    _one_line_error(folder, r"relocate/config.json: not readable JSON")
    (folder / "config.json").unlink()
    _one_line_error(folder, r"relocate/config.json: missing")
    _one_line_error(tmp_path / "nowhere", r"nowhere: no such checkpoint file or folder")


def test_a_garbage_safetensors_header_is_one_line(tmp_path):
    folder = _folder(tmp_path)
    (folder / "model.safetensors").write_bytes((10**12).to_bytes(8, "little") + b"{garbage" * 64)
    _one_line_error(folder, r"relocate/model.safetensors: not a readable safetensors file: .*header")
    (folder / "model.safetensors").write_bytes(b"")
    _one_line_error(folder, r"model.safetensors: not a readable safetensors file")
    (folder / "model.safetensors").unlink()
    _one_line_error(folder, r"relocate/model.safetensors: missing")


def test_weights_of_another_shape_are_one_line_naming_the_tensor(tmp_path):
    ck = _ckpt()
    save_checkpoint(tmp_path / "relocate", Checkpoint(ck.config.replace(down_dims=(32, 64, 128)), ck.weights,
                                                      ck.obs_normalizer, ck.action_normalizer, {}))
    with pytest.raises(CheckpointError) as e:
        load_policy(tmp_path / "relocate", compile=False)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{tmp_path / 'relocate' / 'model.safetensors'}: weights do not fit the config: tensor ")
    assert re.search(r"has shape \(16, .*\), the config's network has \(32, .*\) \(and \d+ more tensors\)$", msg), msg
    trimmed = dict(ck.weights)
    dropped = sorted(trimmed)[0]
    del trimmed[dropped]
    save_checkpoint(tmp_path / "short", Checkpoint(ck.config, trimmed, ck.obs_normalizer, ck.action_normalizer, {}))
    with pytest.raises(CheckpointError, match=rf"short/model.safetensors: weights do not fit the config: missing 1 tensors \({re.escape(dropped)}\)$"):
        load_policy(tmp_path / "short", compile=False)


def test_a_folder_loads_without_unpickling_anything(tmp_path, monkeypatch):
    folder = _folder(tmp_path)

    def refuse(*a, **k):
        raise AssertionError("a checkpoint folder was unpickled")

    for mod, name in ((torch, "load"), (pickle, "load"), (pickle, "loads"), (pickle, "Unpickler")):
        monkeypatch.setattr(mod, name, refuse)
    assert load_checkpoint(folder).config.obs_dim == 39


class MarkerPayload:
    """Unpickling this creates the marker file: proof that a loader ran pickled code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("wrap", ["inside", "bare"])
def test_a_pt_with_a_pickle_payload_is_refused_and_never_runs(tmp_path, wrap):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    good = torch.load(_saved_pt(tmp_path), weights_only=True)
    torch.save({**good, "weights": {**good["weights"], "x": MarkerPayload(marker)}} if wrap == "inside"
               else MarkerPayload(marker), path)
    with pytest.raises(CheckpointError, match=r"evil.pt: not a readable rnrdp checkpoint .*non-tensor objects"):
        load_checkpoint(path)
    assert not marker.exists()
    # the converter reads through the same loader: nothing runs, nothing is written
    from rnrdp.export import main
    assert main([str(path), str(tmp_path / "out")]) == 2
    assert not marker.exists() and not (tmp_path / "out").exists()


def _saved_pt(tmp_path):
    path = tmp_path / "good.pt"
    save_checkpoint(path, _ckpt())
    return path


def test_rnrdp_train_writes_a_folder_and_resumes_it(tmp_path, capsys):
    from rnrdp.train import cli

    from tests.rnrdp.train.test_train_cli import write_minari

    write_minari(tmp_path / "demos" / "toy-v0", "Toy-v0")
    out = tmp_path / "run"

    def argv(iters, *extra):
        return ["--data", str(tmp_path / "demos" / "toy-v0"), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out),
                "--down-dims", "16,32,64", "--step-embed-dim", "16", "-f", "6", "--precision", "fp32",
                "--diag-windows", "0", "--batch-size", "8", "--device", "cpu", "--no-progress",
                "--warmup-steps", "1", "--iters", str(iters), *extra]

    assert cli.main(argv(2)) == 0
    assert (out / "model.safetensors").is_file() and (tmp_path / "run.resume").is_file()
    assert load_checkpoint(out).provenance["iterations"] == 2
    capsys.readouterr()
    assert cli.main(argv(4, "--resume")) == 0
    assert f"resuming from iteration 2 of 4 ({tmp_path / 'run.resume'})" in capsys.readouterr().out
    ck = load_checkpoint(out)
    assert ck.provenance["iterations"] == 4 and ck.provenance["train_config"]["iters"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "run", "run.resume"]


def test_a_converted_pt_path_finds_its_folder_and_the_files_are_readable_by_all(tmp_path):
    """``X.pt`` that is gone but whose folder ``X/`` exists loads the folder (the shipped
    checkpoints moved so, and older commands name the files); the folder's files get the
    umask's permissions, not safetensors' 0600."""
    folder = _folder(tmp_path)
    got = load_checkpoint(tmp_path / "relocate.pt")
    want = _ckpt().weights
    assert got.path == str(folder) and set(got.weights) == set(want)
    assert all(torch.equal(got.weights[k], want[k]) for k in want)
    umask = os.umask(0)
    os.umask(umask)
    for name in ("model.safetensors", "config.json", "provenance.json"):
        assert (folder / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    with pytest.raises(CheckpointError, match="no such checkpoint file or folder"):
        load_checkpoint(tmp_path / "other.pt")
