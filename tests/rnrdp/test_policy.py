"""The compiled inference graph: same actions as the module, any batch, both kinds."""

from __future__ import annotations

import pytest
import torch


def _episode(pol, seeds, obs_seq):
    st = pol.new_state(seeds)
    out = []
    with torch.inference_mode():
        for o in obs_seq:
            a, nfe = pol.act(st, o)
            out.append((a.clone(), nfe.clone()))
    return out


@pytest.mark.parametrize("kind,cfg", [("rnrdp", dict(buffer_size=12)), ("rnrdp", dict(buffer_size=7)), ("dp", dict(pred_horizon=8, action_horizon=4))])
@pytest.mark.parametrize("batch", [1, 5])
def test_compiled_policy_gives_the_modules_actions(policy_factory, kind, cfg, batch):
    eager = policy_factory(kind, cfg=cfg, seed=3)
    comp = policy_factory(kind, cfg=cfg, seed=3)
    assert comp.compile_for_inference() and comp.compiled and comp.net is not comp.model
    assert not eager.compiled and eager.net is eager.model
    g = torch.Generator().manual_seed(1)
    obs = [torch.randn(batch, 5, generator=g) * 2 for _ in range(10)]
    seeds = list(range(batch))
    for (a1, n1), (a2, n2) in zip(_episode(eager, seeds, obs), _episode(comp, seeds, obs)):
        assert torch.equal(n1, n2)
        torch.testing.assert_close(a2, a1, rtol=1e-5, atol=1e-6)

