"""Training options end to end on a tiny model: the normaliser floor."""

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint, load_policy
from rnrdp.config import ConfigError, PolicyConfig, TrainConfig
from rnrdp.data import Episode
from rnrdp.train import cli
from rnrdp.train.loop import train

TINY = dict(buffer_size=6, down_dims=(16, 32, 64), step_embed_dim=16, task="toy")


def toy_episodes(n=6, T=30, seed=0):
    """obs dim 1 barely moves (span ~6.9e-4, like Relocate's ARRz), action dim 2 is constant."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        obs = rng.normal(size=(T, 3)).astype(np.float32)
        obs[:, 1] = 0.3 + rng.uniform(0, 6.9e-4, T)
        act = rng.uniform(-1, 1, size=(T, 3)).astype(np.float32)
        act[:, 2] = 0.25
        eps.append(Episode(obs=obs, actions=act))
    return eps


def _train(tmp_path, name="m.pt", kind="rnrdp", **tkw):
    cfg = PolicyConfig(kind=kind, obs_dim=3, action_dim=3, action_horizon=4, **TINY)
    tcfg = TrainConfig(**{**dict(iters=3, batch_size=8, warmup_steps=1, ckpt_every=0, diag_windows=0), **tkw})
    out = tmp_path / name
    return out, train(cfg, tcfg, toy_episodes(), out, device="cpu", progress=False)


@pytest.mark.parametrize("floor", [0.02, None])
def test_checkpoint_saved_with_the_floor_loads_with_it(tmp_path, floor):
    out, _ = _train(tmp_path, norm_min_range=floor, precision="fp32")
    ck = load_checkpoint(out)
    assert ck.obs_normalizer.min_range == floor and ck.action_normalizer.min_range == floor
    assert ck.provenance["train_config"]["norm_min_range"] == floor
    if floor is None:
        assert float(ck.obs_normalizer.scale[1]) > 2000  # the amplification the floor removes
    else:
        assert float(ck.obs_normalizer.scale[1]) == pytest.approx(100.0)
        assert ck.obs_normalizer.floored.tolist() == [False, True, False]
        assert ck.action_normalizer.floored.tolist() == [False, False, True]
    pol = load_policy(out)
    a, _ = pol.act(pol.new_state(0), torch.tensor([[0.0, 0.3, 0.0]]))
    assert torch.isfinite(a).all()
    if floor is not None:  # a constant action dim comes back within its widened half-range (< floor)
        assert abs(float(a[0, 2]) - 0.25) <= 1 / float(ck.action_normalizer.scale[2]) + 1e-6 <= floor


def test_cli_floor_option_and_resume_mismatch_is_one_line(tmp_path, capsys):
    import h5py

    path = tmp_path / "toy.hdf5"
    eps = toy_episodes(3, 40)
    with h5py.File(path, "w") as h5:
        h5["observations"] = np.concatenate([e.obs for e in eps])
        h5["actions"] = np.concatenate([e.actions for e in eps])
        t = np.zeros(120, bool)
        t[[39, 79, 119]] = True
        h5["terminals"] = t
        h5["timeouts"] = np.zeros(120, bool)
    out = tmp_path / "c.pt"
    base = ["--data", str(path), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out), "--batch-size", "8",
            "--device", "cpu", "--no-progress", "--down-dims", "16,32,64", "--step-embed-dim", "16", "-f", "6",
            "--warmup-steps", "1"]
    assert cli.main([*base, "--iters", "2", "--norm-min-range", "0"]) == 0
    assert load_checkpoint(out).obs_normalizer.min_range is None
    capsys.readouterr()
    assert cli.main([*base, "--iters", "3", "--resume"]) == 2  # default floor 0.02 vs a file trained without
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-train: error: --resume:") and "--norm-min-range 0" in err and "\n" not in err
    assert cli.main([*base, "--iters", "3", "--resume", "--norm-min-range", "0"]) == 0
    assert cli.main([*base, "--iters", "1", "--norm-min-range", "-1"]) == 2
    assert "norm_min_range" in capsys.readouterr().err


def test_train_config_validates_the_floor():
    with pytest.raises(ConfigError, match="norm_min_range"):
        TrainConfig(norm_min_range=0.0)
