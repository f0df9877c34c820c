"""Short training on a synthetic bimodal task: loss falls, RNR-DP rollouts commit to one
mode for a whole episode, and different seeds pick different modes.

The rollout test measures rates over many seeds instead of asking every one of a few
rollouts to clear a bar: a 500-iteration CPU training is not bitwise the same on every CPU,
and a trained relay still leaves the odd episode undecided (|sum| 0.45 against a 0.48 bar
failed on a fresh machine).  The margins are measured (see the constants below)."""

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


# Rollouts, one session per seed.  Measured on nine trainings of this recipe (training seeds
# 0-4 at lr 2e-3 and 0-3 at the former 1e-3: a CPU-to-CPU difference is of that kind): they
# committed 95-100% of 40 episodes at lr 2e-3 (70-100% at 1e-3), with 22-45% of them on the
# rarer mode (15-50% at 1e-3).  Relays broken on purpose on those checkpoints (patched in a
# scratch process): the buffer redrawn every step commits 0%, fresh noise put at the head
# 3-7%; the session seed ignored, or no noise at all, puts all 40 on one mode.
N_ROLLOUTS = 40
MIN_COMMITTED = 0.6  # of the episodes
MIN_EACH_MODE = 4  # episodes on the rarer mode (10%)


def rollout(policy, seeds: list[int]) -> np.ndarray:
    """Actions ``(N, T)`` of ``N = len(seeds)`` episodes, stepped as one batch of sessions
    (each draws from its own seed's stream, so batching changes no episode)."""
    state = policy.new_state(seeds)
    y = torch.zeros(len(seeds))
    actions = []
    with torch.no_grad():
        for t in range(T):
            a, _ = policy.act(state, torch.stack([y, torch.full_like(y, t / T)], 1))  # (N, 1)
            y = y + a[:, 0]
            actions.append(a[:, 0].numpy())
    return np.stack(actions, 1)


def committed(acts: np.ndarray) -> np.ndarray:
    """Per episode of ``acts (N, T)``: it travels far one way (a unimodal regressor averages
    the modes to ~0), and from a third of the way in nearly every step moves that way."""
    sign = np.sign(acts.sum(1, keepdims=True))
    far = np.abs(acts.sum(1)) > 0.4 * T * STEP
    steady = np.mean(np.sign(acts[:, T // 3 :]) == sign, axis=1) >= 0.9
    return far & steady


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("mm") / "bimodal.pt"
    cfg = PolicyConfig(
        kind="rnrdp", obs_dim=2, action_dim=1, buffer_size=8, down_dims=(16, 32, 64), step_embed_dim=16,
        pad_mode="repeat", task="bimodal",
    )
    # lr 2e-3: the same 500 iterations end at about half of 1e-3's loss, and commit more often
    tcfg = TrainConfig(iters=500, batch_size=32, lr=2e-3, warmup_steps=50, seed=0, ckpt_every=0)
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
    acts = rollout(load_policy(out), list(range(N_ROLLOUTS)))
    ok = committed(acts)
    sums = acts.sum(1).round(2)
    assert ok.mean() >= MIN_COMMITTED, (ok.mean(), sums, acts[~ok].round(3))
    ups, downs = int((sums > 0).sum()), int((sums < 0).sum())
    assert min(ups, downs) >= MIN_EACH_MODE, (ups, downs, sums)
