"""Short training on a synthetic bimodal task: loss falls, RNR-DP rollouts commit to one
mode for a whole episode, and different seeds pick different modes."""

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint, load_policy
from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.data import Episode
from rnrdp.train.loop import train

T, STEP = 24, 0.05


def bimodal_demos(n: int, seed: int = 0) -> list[Episode]:
    """A point starts at y = 0 and moves up or down by STEP per step; which way is a coin flip
    per demonstration, so the observation at t = 0 does not tell the mode."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        sign = 1.0 if i % 2 == 0 else -1.0
        a = np.full((T, 1), sign * STEP, dtype=np.float32) + rng.normal(0, 0.003, (T, 1)).astype(np.float32)
        y = np.concatenate([[0.0], np.cumsum(a[:, 0])]).astype(np.float32)
        phase = np.arange(T + 1, dtype=np.float32) / T
        eps.append(Episode(obs=np.stack([y, phase], 1), actions=a))
    return eps


def rollout(policy, seed: int) -> np.ndarray:
    state = policy.new_state(seed)
    y, actions = 0.0, []
    for t in range(T):
        a, _ = policy.act(state, torch.tensor([[y, t / T]], dtype=torch.float32))
        y += float(a[0, 0])
        actions.append(float(a[0, 0]))
    return np.array(actions)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("mm") / "bimodal.pt"
    cfg = PolicyConfig(
        kind="rnrdp", obs_dim=2, action_dim=1, buffer_size=8, down_dims=(16, 32, 64), step_embed_dim=16,
        pad_mode="repeat", task="bimodal",
    )
    tcfg = TrainConfig(iters=500, batch_size=32, lr=1e-3, warmup_steps=50, seed=0, ckpt_every=0)
    summary = train(cfg, tcfg, bimodal_demos(40), out, device="cpu", progress=False)
    return out, summary


def test_loss_falls(trained):
    _, summary = trained
    losses = summary["losses"]
    assert len(losses) == 500
    assert np.mean(losses[-50:]) < 0.5 * np.mean(losses[:20]), (np.mean(losses[:20]), np.mean(losses[-50:]))


def test_checkpoint_records_provenance(trained):
    out, _ = trained
    ck = load_checkpoint(out)
    assert ck.provenance["iterations"] == 500
    assert ck.provenance["final_loss"] > 0
    assert ck.config.buffer_size == 8


def test_rollouts_stay_on_one_mode_and_modes_differ_across_seeds(trained):
    out, _ = trained
    policy = load_policy(out)
    modes = []
    for seed in range(10):
        acts = rollout(policy, seed)
        sign = np.sign(acts.sum())
        # committed: the episode travels far one way, and from a third of the way in nearly
        # every step moves that way (a unimodal regressor would average the modes to ~0)
        assert abs(acts.sum()) > 0.4 * T * STEP, (seed, acts.round(3))
        assert np.mean(np.sign(acts[T // 3 :]) == sign) >= 0.9, (seed, acts.round(3))
        modes.append(sign)
    assert {1.0, -1.0} <= set(modes), modes
