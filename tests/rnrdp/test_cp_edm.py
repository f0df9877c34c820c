"""Consistency Policy distilled from a DP-EDM teacher (the Consistency Policy paper's and the
RNR-DP paper's setting): the student's boundary and chain, its first action against a hand
computation, batching, the teacher's Heun step, distillation (what it keeps, that it learns),
``rnrdp-train --teacher EDM``, serving, and the runtimes it declines."""

import pytest
import torch

from rnrdp import edm, noise
from rnrdp.checkpoint import Checkpoint, load_checkpoint, load_policy, save_checkpoint
from rnrdp.config import ConfigError, PolicyConfig, TrainConfig
from rnrdp.cp import ConsistencyPolicy, edm_chain_sigmas
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.runtime import apply_runtime
from rnrdp.train.distill import edm_consistency_loss
from rnrdp.train.loop import TrainError, normalized_windows, student_config, train
from tests.rnrdp.test_cp import _episodes, assert_batched_mid_chain_acts_as_alone

SMALL = dict(down_dims=(16, 32, 64), step_embed_dim=16)


def make_student(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = PolicyConfig(kind="cp", cp_teacher="edm", obs_dim=5, action_dim=3, **SMALL)
    on = MinMaxNormalizer(low=-torch.ones(5) * 2, high=torch.ones(5) * 2)
    an = MinMaxNormalizer(low=-torch.ones(3) * 3, high=torch.ones(3) * 3)
    return ConsistencyPolicy(cfg, build_model(cfg), on, an, **kw)


# -- the formulas ---------------------------------------------------------------------------


def test_the_chain_starts_at_sigma_max_and_spends_no_nfe_at_sigma_min():
    assert edm_chain_sigmas(1).tolist() == [80.0]
    s8 = edm_chain_sigmas(8)
    torch.testing.assert_close(s8, edm.heun_sigmas(9)[:8])
    assert s8[0] == 80.0 and bool((s8[1:] < s8[:-1]).all()) and float(s8[-1]) > 10 * edm.SIGMA_MIN
    with pytest.raises(ValueError, match="at least 1 step, got 0"):
        edm_chain_sigmas(0)


def test_the_student_is_the_identity_at_sigma_min_and_edms_denoiser_far_above_it():
    c_skip, c_out, c_in, c_noise = edm.consistency_precondition(torch.tensor([edm.SIGMA_MIN, 80.0], dtype=torch.float64))
    assert c_skip[0] == 1.0 and c_out[0] == 0.0
    e_skip, e_out, e_in, e_noise = edm.precondition(torch.tensor([edm.SIGMA_MIN, 80.0], dtype=torch.float64))
    torch.testing.assert_close(c_in, e_in)
    torch.testing.assert_close(c_noise, e_noise)
    torch.testing.assert_close(c_out[1], e_out[1], rtol=1e-4, atol=0)  # 80 - 0.002 vs 80
    net = build_model(PolicyConfig(kind="cp", cp_teacher="edm", obs_dim=5, action_dim=3, **SMALL))
    x = torch.randn(2, 16, 3)
    f = edm.denoiser(net, x, torch.full((2,), edm.SIGMA_MIN), torch.randn(2, 10), clip=False, consistency=True)
    torch.testing.assert_close(f, x)


def test_the_teachers_heun_step_is_exact_on_a_constant_denoiser():
    # D(x; sigma) = a0: the ODE dx/dsigma = (x - a0) / sigma has x(s') = a0 + (x - a0) s' / s,
    # and Heun's two slopes are equal along it, so one step lands exactly
    # (in float64: into 0.002 the second slope divides a float32 rounding by 0.002)
    a0 = torch.randn(3, 16, 2, dtype=torch.float64)
    x = a0 + 5.0 * torch.randn(3, 16, 2, dtype=torch.float64)
    s = torch.tensor([5.0, 2.0, 0.7], dtype=torch.float64)
    s_next = torch.tensor([2.0, 0.7, 0.002], dtype=torch.float64)
    out = edm.heun_step(lambda x_, sig: a0, x, s, s_next)
    torch.testing.assert_close(out, a0 + (x - a0) * (s_next / s)[:, None, None])


# -- the chain as served --------------------------------------------------------------------


def test_one_step_executes_the_students_estimate_at_80_z_from_the_first_draw():
    p = make_student(num_inference_steps=1)
    st = p.new_state(7)
    obs = torch.randn(1, 5)
    actions, nfes = zip(*[p.act(st, obs) for _ in range(8)])
    assert [int(n) for n in nfes] == [1] + [0] * 7
    z = noise.draw(torch.tensor([7]), torch.tensor([0]), (16, 3))  # the session's first draw
    cond = p.obs_normalizer.normalize(obs).repeat(1, 2)  # the first obs fills the window
    with torch.no_grad():
        x0 = edm.denoiser(p.model, 80.0 * z, torch.tensor([80.0]), cond, clip=True, consistency=True)
    torch.testing.assert_close(torch.cat(actions), p.action_normalizer.unnormalize(x0[0, 1:9]))
    assert p.describe().startswith("Consistency Policy, distilled from DP-EDM, one step: 1 NFE")


def test_an_8_step_chain_renoises_each_estimate_to_the_next_level_with_the_sessions_draws():
    p = make_student(num_inference_steps=8)
    st = p.new_state(3)
    obs = torch.randn(1, 5)
    a, nfe = p.act(st, obs)
    assert int(nfe) == 8
    sig = edm_chain_sigmas(8)
    cond = p.obs_normalizer.normalize(obs).repeat(1, 2)
    x = 80.0 * noise.draw(torch.tensor([3]), torch.tensor([0]), (16, 3))
    with torch.no_grad():
        for i in range(8):
            x0 = edm.denoiser(p.model, x, sig[i : i + 1], cond, clip=True, consistency=True)
            if i < 7:
                z = noise.draw(torch.tensor([3]), torch.tensor([i + 1]), (16, 3))
                x = x0 + float((sig[i + 1] ** 2 - edm.SIGMA_MIN**2).sqrt()) * z
    torch.testing.assert_close(a, p.action_normalizer.unnormalize(x0[0, 1:2]), rtol=1e-5, atol=1e-5)


def test_sessions_batched_mid_chain_act_as_alone():
    assert_batched_mid_chain_acts_as_alone(make_student(num_inference_steps=4))


def test_cp_teacher_is_checked_and_left_out_of_older_configs():
    with pytest.raises(ConfigError, match="cp_teacher='ddim'"):
        PolicyConfig(kind="cp", cp_teacher="ddim", obs_dim=2, action_dim=2)
    with pytest.raises(ConfigError, match="cp_teacher='edm' is for kind cp, not kind 'dp'"):
        PolicyConfig(kind="dp", cp_teacher="edm", obs_dim=2, action_dim=2)
    with pytest.raises(ConfigError, match="cp_edm_steps=1"):
        TrainConfig(cp_edm_steps=1)
    assert "cp_teacher" not in PolicyConfig(kind="cp", obs_dim=2, action_dim=2).to_dict()
    cfg = PolicyConfig(kind="cp", cp_teacher="edm", obs_dim=2, action_dim=2)
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg


# -- distillation ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """A DP-EDM with seeded, untrained weights on the toy demos' normalisers: its ODE is far
    from anything the student's initial weights agree with, so distillation has work to do."""
    out = tmp_path_factory.mktemp("cpedm") / "teacher"
    cfg = PolicyConfig(kind="edm", obs_dim=3, action_dim=3, task="toy", **SMALL)
    _, on, an = normalized_windows(_episodes(), cfg, TrainConfig(iters=1, batch_size=8))
    torch.manual_seed(0)
    weights = {k: v.clone() for k, v in build_model(cfg).state_dict().items()}
    save_checkpoint(out, Checkpoint(cfg, weights, on, an, {"iterations": 0}))
    return load_checkpoint(out)


def _cd_loss(weights, teacher_ck, cfg, tcfg, batch):
    student, teacher_net = build_model(cfg), build_model(teacher_ck.config)
    student.load_state_dict(weights)
    teacher_net.load_state_dict(teacher_ck.weights)
    g = torch.Generator().manual_seed(123)
    with torch.no_grad():
        return float(edm_consistency_loss(student.eval(), teacher_net.eval(), cfg, tcfg, *batch, g))


def test_distillation_from_edm_keeps_the_teacher_and_lowers_its_loss(teacher, tmp_path):
    cfg = student_config(teacher.config)
    assert cfg.kind == "cp" and cfg.cp_teacher == "edm"
    tcfg = TrainConfig(iters=200, batch_size=32, lr=1e-3, warmup_steps=10, ckpt_every=0, diag_windows=0,
                       precision="fp32", cp_dsm_weight=0.0, cp_edm_steps=6)
    out = tmp_path / "cp"
    train(cfg, tcfg, _episodes(), out, device="cpu", progress=False, log=None, teacher=teacher)
    ck = load_checkpoint(out)
    assert ck.config == cfg and ck.provenance["teacher"]["checkpoint"] == teacher.path
    torch.testing.assert_close(ck.action_normalizer.scale, teacher.action_normalizer.scale)
    win, _, _ = normalized_windows(_episodes(), cfg, tcfg, (teacher.obs_normalizer, teacher.action_normalizer))
    batch = win.gather(torch.arange(64))
    start, end = _cd_loss(teacher.weights, teacher, cfg, tcfg, batch), _cd_loss(ck.weights, teacher, cfg, tcfg, batch)
    assert end < 0.65 * start, (start, end)  # 0.046 -> 0.022 when measured (100 iterations: 0.030; 300: 0.016)
    pol = load_policy(out, sampler="cm", num_inference_steps=8)
    a, nfe = pol.act(pol.new_state(0), torch.zeros(1, 3))
    assert torch.isfinite(a).all() and int(nfe) == 8 and pol.from_edm


def test_a_student_whose_config_is_not_its_edm_teachers_is_refused(teacher, tmp_path):
    tcfg = TrainConfig(iters=2, batch_size=8, warmup_steps=1, ckpt_every=0, diag_windows=0)
    with pytest.raises(TrainError, match="cp_teacher 'edm'"):
        train(teacher.config.replace(kind="cp"), tcfg, _episodes(), tmp_path / "a", device="cpu", progress=False,
              log=None, teacher=teacher)


def test_rnrdp_train_distils_an_edm_checkpoint_and_it_serves_without_an_export(teacher, tmp_path, capsys):
    from rnrdp.train import cli
    from tests.rnrdp.train.test_train_cli import write_minari

    ds = tmp_path / "demos" / "toy-v0"
    write_minari(ds, "Toy-v0", n=3, T=30)
    # the teacher must act on the demos' env: one made for them
    cfg = PolicyConfig(kind="edm", obs_dim=3, action_dim=2, task="toy", env_id="Toy-v0", **SMALL)
    tpath = tmp_path / "edm"
    save_checkpoint(tpath, Checkpoint(cfg, build_model(cfg).state_dict(), teacher.obs_normalizer,
                                      MinMaxNormalizer(low=-torch.ones(2), high=torch.ones(2)), {"iterations": 0}))
    out = tmp_path / "cp"
    rc = cli.main(["--data", str(ds), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out), "--policy", "cp",
                   "--teacher", str(tpath), "--iters", "3", "--batch-size", "8", "--precision", "fp32",
                   "--diag-windows", "0", "--device", "cpu", "--no-progress", "--cp-edm-steps", "5"])
    assert rc == 0
    said = capsys.readouterr().out
    assert "EDM's sigma, 5 Karras levels" in said and "--policy cp keeps its teacher's network" in said
    ck = load_checkpoint(out)
    assert ck.config.cp_teacher == "edm" and ck.config.down_dims == (16, 32, 64)
    pol = load_policy(out, sampler="cm", num_inference_steps=1)
    info = apply_runtime(pol, "openvino", checkpoint=str(out))
    assert "EDM-distilled Consistency Policy's noise levels are continuous" in info.note
