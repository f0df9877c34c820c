"""bench/late_replan.py on small checkpoints in the real Relocate simulator: a late plan
holds the last action, so a chunked policy answers fewer observations per episode, and a
policy whose acts cost one NFE is never held."""

from __future__ import annotations


import torch

from rnrdp.checkpoint import load_policy
from rnrdp_server.testing import make_checkpoint



def test_late_plans_hold_the_last_action(tmp_path, bench_script):
    from rnrdp_sim.envs import resolve_env

    bench = bench_script("late_replan")
    spec = resolve_env("Relocate", max_episode_steps=40)
    dp = load_policy(make_checkpoint(tmp_path / "dp.pt", "dp", obs_dim=39, action_dim=30), sampler="ddim",
                     num_inference_steps=2)
    relay = load_policy(make_checkpoint(tmp_path / "rnrdp.pt", "rnrdp", obs_dim=39, action_dim=30, buffer_size=8))
    make = bench._env_factory(dp, spec, None, None, None)
    torch.set_num_threads(1)
    # DP plans every 8 acts (2 NFE): on time it answers all 40 steps. With every plan after the
    # first 3 steps late, a chunk spans 11 steps for 8 acts: 8 + 11 + 11 steps take 24 acts, and
    # the last 10 steps take 7 more (3 held), so 31 observations are answered
    assert bench.run(dp, spec, make, [0], 0, 2)[1] == 40
    assert bench.run(dp, spec, make, [0], 3, 2)[1] == 31
    # the relay's acts cost 1 NFE after laddering: never late
    assert bench.run(relay, spec, make, [0], 3, 2)[1] == 40
