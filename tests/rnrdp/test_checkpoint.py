"""Checkpoint round trip and rejection of bad files."""

import pickle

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
