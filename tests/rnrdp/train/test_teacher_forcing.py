"""Teacher-forced rollouts (rnrdp.train.teacher_forcing): a buffer started from the demo is
told apart from one laddered from noise, fresh starts report the closest demo step, and the
CLI prints its three lines for a trained checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rnrdp.config import PolicyConfig
from rnrdp.data import Episode
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.relay import RelayPolicy
from rnrdp.train import cli as train_cli
from rnrdp.train.teacher_forcing import fresh_starts, main, rollout_errors

from tests.rnrdp.train.test_train_cli import TINY, write_minari


class KeepsBuffer(torch.nn.Module):
    """Sample prediction that returns its input: the executed action is whatever the buffer's
    head holds, so only where the buffer came from decides the error."""

    def forward(self, x, levels, cond):
        return x


def demo(T=40, seed=0):
    g = np.random.default_rng(seed)
    return Episode(obs=g.normal(size=(T + 1, 3)).astype(np.float32),
                   actions=np.clip(g.normal(0, 0.5, size=(T, 2)), -1, 1).astype(np.float32))


def policy():
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=2, buffer_size=24, prediction_type="sample")
    norms = MinMaxNormalizer.fit(torch.randn(64, 3)), MinMaxNormalizer.fit(torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    return RelayPolicy(cfg, KeepsBuffer(), *norms)


def test_a_buffer_from_the_demo_tracks_it_where_a_laddered_one_does_not():
    ep = demo()
    laddered = rollout_errors(policy(), ep)
    from_demo = rollout_errors(policy(), ep, from_demo_buffer=True)
    assert laddered.shape == from_demo.shape == (40,)
    # the first action is the demo's own, noised at level 0 (std 0.05 at f = 24)
    assert float(from_demo[0]) < 0.15 < float(laddered[0])
    assert float(from_demo[:3].mean()) < 0.5 * float(laddered[:3].mean())


def test_fresh_starts_name_the_closest_demo_step():
    ep = demo()
    rows = fresh_starts(policy(), ep, [0, 5])
    assert [r[0] for r in rows] == [0, 5]
    assert all(r[1] >= 0 and 0 <= r[2] < 40 for r in rows)


def test_from_demo_buffer_needs_rnrdp():
    from rnrdp.dp import DiffusionPolicy

    cfg = PolicyConfig(kind="dp", obs_dim=3, action_dim=2, pred_horizon=8, action_horizon=4, prediction_type="sample")
    norms = MinMaxNormalizer.fit(torch.randn(64, 3)), MinMaxNormalizer.fit(torch.randn(64, 2))
    pol = DiffusionPolicy(cfg, KeepsBuffer(), *norms, sampler="ddim", num_inference_steps=2)
    with pytest.raises(ValueError, match="RNR-DP"):
        rollout_errors(pol, demo(), from_demo_buffer=True)


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_cli_prints_its_lines_for_a_trained_checkpoint(tmp_path, capsys, kind):
    ds = tmp_path / "demos" / "toy-v0"
    write_minari(ds, "Toy-v0")
    out = tmp_path / "t.pt"
    argv = ["--data", str(ds), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out), "--policy", kind,
            "--iters", "2", "--warmup-steps", "1", *TINY]
    assert train_cli.main(argv) == 0
    capsys.readouterr()
    assert main(["--ckpt", str(out), "--data", str(ds), "--block", "10"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("rollout: mean |action error| per 10 steps: ") and len(lines[0].split(": ")[-1].split()) == 3
    assert lines[1].startswith("fresh sessions: step 0: error ")
    assert (len(lines) == 3 and lines[2].startswith("from the demo's buffer")) == (kind == "rnrdp")
    assert main(["--ckpt", str(out), "--data", str(ds), "--episode", "9"]) == 2
    assert "--episode 9: the demos have 3 episodes" in capsys.readouterr().err
