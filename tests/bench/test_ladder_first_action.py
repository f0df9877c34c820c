"""bench/ladder_first_action.py's measurement on a small checkpoint: one first action per
episode for each --init, and laddering under either labelling leaves a buffer far closer
to the other's than the pure-noise start's."""

from __future__ import annotations


import numpy as np

from rnrdp_server.testing import make_checkpoint



def test_first_actions_per_init(tmp_path, bench_script):
    ckpt = make_checkpoint(tmp_path / "tiny.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=8)
    obs = np.random.default_rng(0).standard_normal((6, 5)).astype(np.float32)
    got = bench_script("ladder_first_action").first_actions(ckpt, obs)
    assert set(got) == {"ladder", "ladder-matched", "noise"}
    (a0, b0), (am, bm), (an, bn) = got["ladder"], got["ladder-matched"], got["noise"]
    assert a0.shape == am.shape == an.shape == (6, 3) and b0.shape == (6, 8, 3)
    assert not np.array_equal(b0, bm)  # the labels did change the context
    assert np.abs(bm - b0).mean() < 0.5 * np.abs(bn - b0).mean()
