"""Consistency Policy: the chain's levels and NFEs, one step straight to the clean estimate,
batching, and distillation from a DP teacher (what it keeps, what it refuses, that it learns)."""

import numpy as np
import pytest
import torch

from rnrdp import noise
from rnrdp.checkpoint import Checkpoint, load_checkpoint, load_policy, save_checkpoint
from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.cp import ConsistencyPolicy, chain_timesteps
from rnrdp.data import Episode
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.schedule import make_schedule, predict_x0
from rnrdp.state import ChunkState
from rnrdp.train.distill import consistency_loss
from rnrdp.train.loop import TrainError, normalized_windows, train

SMALL = dict(down_dims=(16, 32, 64), step_embed_dim=16)


def make_cp(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = PolicyConfig(kind="cp", obs_dim=5, action_dim=3, prediction_type="sample", **SMALL)
    on = MinMaxNormalizer(low=-torch.ones(5) * 2, high=torch.ones(5) * 2)
    an = MinMaxNormalizer(low=-torch.ones(3) * 3, high=torch.ones(3) * 3)
    return ConsistencyPolicy(cfg, build_model(cfg), on, an, **kw)


def test_chain_levels_start_at_the_top_and_descend_evenly():
    assert chain_timesteps(100, 8).tolist() == [99, 87, 74, 62, 50, 37, 25, 12]
    assert chain_timesteps(100, 1).tolist() == [99]
    with pytest.raises(ValueError, match="1 to 100 steps, got 0"):
        chain_timesteps(100, 0)


@pytest.mark.parametrize("steps", [1, 8])
def test_one_chain_per_chunk(steps):
    p = make_cp(num_inference_steps=steps)
    st = p.new_state([0, 1])
    costs = [p.act(st, torch.randn(2, 5))[1].tolist() for _ in range(9)]
    assert costs == [[steps] * 2] + [[0, 0]] * 7 + [[steps] * 2]
    assert p.nfe_per_action() == steps / 8 and p.first_act_nfe == steps
    assert p.metadata()["sampler"] == "cm" and p.describe().startswith("Consistency Policy, " + (
        "one step" if steps == 1 else "a 8-step chain"))


def test_one_step_executes_the_networks_clean_estimate_from_the_first_draw():
    p = make_cp(num_inference_steps=1)
    st = p.new_state(7)
    obs = torch.randn(1, 5)
    actions = [p.act(st, obs)[0] for _ in range(8)]
    z = noise.draw(torch.tensor([7]), torch.tensor([0]), (16, 3))  # the session's first draw
    cond = p.obs_normalizer.normalize(obs).repeat(1, 2)  # the first obs fills the window
    with torch.no_grad():
        x0 = predict_x0(p.schedule, p.model(z, torch.full((1, 16), 99), cond), z, torch.tensor([[99]]), "sample")
    want = p.action_normalizer.unnormalize(x0[0, 1:9])  # executed from T_o - 1
    torch.testing.assert_close(torch.cat(actions), want)


def test_sessions_batched_mid_chain_act_as_alone():
    assert_batched_mid_chain_acts_as_alone(make_cp(num_inference_steps=4))


def assert_batched_mid_chain_acts_as_alone(p):
    """A session joined mid-chain by another gets what it gets alone (``p``: obs_dim 5)."""
    obs = torch.randn(10, 5)
    alone_st = p.new_state(3)
    alone = torch.cat([p.act(alone_st, o[None])[0] for o in obs])
    a, b = p.new_state(3), p.new_state(4)
    out = [p.act(a, obs[i : i + 1])[0] for i in range(3)]
    both = ChunkState.stack([a, b])
    for o in obs[3:]:
        out.append(p.act(both, torch.cat([o[None], torch.randn(1, 5)]))[0][:1])
    torch.testing.assert_close(torch.cat(out), alone)


def _episodes(n=8, T=40, seed=0):
    """Actions a smooth function of the observation, so a tiny teacher can learn them."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        obs = np.cumsum(rng.normal(scale=0.1, size=(T, 3)), axis=0).astype(np.float32)
        eps.append(Episode(obs=obs, actions=np.tanh(obs[:, ::-1] * 2).astype(np.float32)))
    return eps


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """An untrained DP (seeded weights) on the toy demos' normalisers: its denoising path is
    far from self-consistent, so distillation has a lot to fix."""
    out = tmp_path_factory.mktemp("cp") / "teacher.pt"
    cfg = PolicyConfig(kind="dp", obs_dim=3, action_dim=3, prediction_type="sample", task="toy", **SMALL)
    _, on, an = normalized_windows(_episodes(), cfg, TrainConfig(iters=1, batch_size=8))
    torch.manual_seed(0)
    weights = {k: v.clone() for k, v in build_model(cfg).state_dict().items()}
    save_checkpoint(out, Checkpoint(cfg, weights, on, an, {"iterations": 0}))
    return load_checkpoint(out)


def _cd_loss(model, teacher_ck, cfg, tcfg, batch):
    teacher_net = build_model(teacher_ck.config)
    teacher_net.load_state_dict(teacher_ck.weights)
    g = torch.Generator().manual_seed(123)
    with torch.no_grad():
        return float(consistency_loss(model, teacher_net.eval(), cfg, tcfg, make_schedule(100), *batch, g))


def test_distillation_keeps_the_teacher_and_lowers_its_loss(teacher, tmp_path):
    cfg = teacher.config.replace(kind="cp")
    tcfg = TrainConfig(iters=100, batch_size=32, lr=1e-3, warmup_steps=10, ckpt_every=0, diag_windows=0,
                       precision="fp32", cp_dsm_weight=0.0)
    out = tmp_path / "cp.pt"
    train(cfg, tcfg, _episodes(), out, device="cpu", progress=False, log=None, teacher=teacher)
    ck = load_checkpoint(out)
    assert ck.config == cfg and ck.provenance["teacher"]["checkpoint"] == teacher.path
    torch.testing.assert_close(ck.action_normalizer.scale, teacher.action_normalizer.scale)  # the teacher's space
    # the consistency loss on a fixed batch falls from the teacher's weights (where training
    # starts): 0.026 -> 0.004 over three seeds when measured
    win, _, _ = normalized_windows(_episodes(), cfg, tcfg, (teacher.obs_normalizer, teacher.action_normalizer))
    batch = win.gather(torch.arange(64))
    start, end = build_model(cfg), build_model(cfg)
    start.load_state_dict(teacher.weights)
    end.load_state_dict(ck.weights)
    assert _cd_loss(end, teacher, cfg, tcfg, batch) < 0.3 * _cd_loss(start, teacher, cfg, tcfg, batch)
    pol = load_policy(out, sampler="cm", num_inference_steps=8)
    a, nfe = pol.act(pol.new_state(0), torch.zeros(1, 3))
    assert torch.isfinite(a).all() and int(nfe) == 8


def test_distillation_refuses_a_missing_or_wrong_teacher(teacher, tmp_path):
    tcfg = TrainConfig(iters=2, batch_size=8, warmup_steps=1, ckpt_every=0, diag_windows=0)
    cp_cfg = teacher.config.replace(kind="cp")
    with pytest.raises(TrainError, match="pass its checkpoint"):
        train(cp_cfg, tcfg, _episodes(), tmp_path / "a.pt", device="cpu", progress=False, log=None)
    with pytest.raises(TrainError, match="keeps its teacher's network"):
        train(cp_cfg.replace(pred_horizon=12), tcfg, _episodes(), tmp_path / "b.pt", device="cpu", progress=False,
              log=None, teacher=teacher)
    with pytest.raises(TrainError, match="not kind dp"):
        train(teacher.config, tcfg, _episodes(), tmp_path / "c.pt", device="cpu", progress=False, log=None,
              teacher=teacher)
