"""DP-EDM: EDM's preconditioning and sigma grid, the Heun chain one NFE at a time (against a
plain Algorithm 1 loop), NFE accounting, batching and seeds, the training loss and a tiny fit,
and the samplers it serves with and refuses."""

import math

import numpy as np
import pytest
import torch

from rnrdp import noise
from rnrdp.checkpoint import load_checkpoint, load_policy
from rnrdp.config import ConfigError, PolicyConfig, TrainConfig
from rnrdp.data import Episode
from rnrdp.edm import EDMPolicy, EDMState, f_target, heun_sigmas, loss_weight, network_levels, precondition
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.train.loop import TrainError, diffusion_loss, train

SMALL = dict(down_dims=(16, 32, 64), step_embed_dim=16)


def make_edm(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = PolicyConfig(kind="edm", obs_dim=5, action_dim=3, **{**SMALL, **kw.pop("cfg", {})})
    on = MinMaxNormalizer(low=-torch.ones(5) * 2, high=torch.ones(5) * 2)
    an = MinMaxNormalizer(low=-torch.ones(3) * 3, high=torch.ones(3) * 3)
    return EDMPolicy(cfg, build_model(cfg), on, an, **kw)


# -- the formulas ---------------------------------------------------------------------------


def test_preconditioning_against_hand_computed_values():
    sigma = torch.tensor([0.5, 2.0, 0.002], dtype=torch.float64)
    c_skip, c_out, c_in, c_noise = precondition(sigma)
    # sigma = 0.5 = sigma_data: sigma^2 + sd^2 = 0.5
    # sigma = 2: 4.25;  sigma = 0.002: 0.250004
    torch.testing.assert_close(c_skip, torch.tensor([0.5, 0.25 / 4.25, 0.25 / 0.250004], dtype=torch.float64))
    torch.testing.assert_close(c_out, torch.tensor([0.25 / math.sqrt(0.5), 1 / math.sqrt(4.25), 0.001 / math.sqrt(0.250004)],
                                                   dtype=torch.float64))
    torch.testing.assert_close(c_in, torch.tensor([math.sqrt(2), 1 / math.sqrt(4.25), 1 / math.sqrt(0.250004)],
                                                  dtype=torch.float64))
    torch.testing.assert_close(c_noise, torch.tensor([-0.1732868, 0.1732868, -1.5536520], dtype=torch.float64))
    torch.testing.assert_close(loss_weight(sigma), torch.tensor([8.0, 4.25, 250004.0], dtype=torch.float64))
    # the network's level: 100 c_noise = 25 ln(sigma)
    torch.testing.assert_close(network_levels(c_noise), 25 * sigma.log())


def test_the_f_target_loss_is_the_lambda_weighted_denoiser_loss():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(4, 16, 3, generator=g, dtype=torch.float64) * 2 - 1
    sigma = torch.tensor([0.002, 0.3, 1.0, 80.0], dtype=torch.float64)
    x = a + sigma[:, None, None] * torch.randn(a.shape, generator=g, dtype=torch.float64)
    out = torch.randn(a.shape, generator=g, dtype=torch.float64)  # any network output F
    c_skip, c_out, _, _ = (v[:, None, None] for v in precondition(sigma))
    d = c_skip * x + c_out * out
    weighted = loss_weight(sigma)[:, None, None] * (d - a) ** 2
    torch.testing.assert_close((out - f_target(a, x, sigma)) ** 2, weighted)


def test_the_sigma_grid_runs_from_80_to_0002_then_0():
    s = heun_sigmas(80)
    assert s.shape == (81,) and s.dtype == torch.float32
    assert float(s[0]) == 80.0 and float(s[79]) == pytest.approx(0.002, rel=1e-6) and float(s[80]) == 0.0
    assert bool((s[1:] < s[:-1]).all())
    # N = 3: the middle level is ((80^(1/7) + 0.002^(1/7)) / 2)^7 = 2.51522...
    torch.testing.assert_close(heun_sigmas(3), torch.tensor([80.0, 2.515219, 0.002, 0.0]), rtol=1e-5, atol=0)
    assert heun_sigmas(2).tolist() == pytest.approx([80.0, 0.002, 0.0])
    assert heun_sigmas(1).tolist() == [80.0, 0.0]
    with pytest.raises(ValueError, match="at least 1 step, got 0"):
        heun_sigmas(0)


# -- the sampler ----------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [1, 2, 8])
def test_two_nfes_a_heun_step_but_one_into_zero(steps):
    p = make_edm(num_inference_steps=steps)
    nfe = 2 * steps - 1
    st = p.new_state([0, 1])
    costs = [p.act(st, torch.randn(2, 5))[1].tolist() for _ in range(9)]
    assert costs == [[nfe] * 2] + [[0, 0]] * 7 + [[nfe] * 2]
    assert p.nfe_per_chunk == nfe and p.first_act_nfe == nfe and p.nfe_per_action() == nfe / 8
    m = p.metadata()
    assert (m["kind"], m["sampler"], m["num_inference_steps"], m["nfe_per_chunk"]) == ("edm", "heun", steps, nfe)
    assert m["description"].startswith(f"DP-EDM (Karras et al. 2022), Heun-{steps}: {nfe} NFE per chunk of T_p = 16")


def test_the_default_is_80_heun_steps_159_nfes_a_chunk():
    p = make_edm()
    assert (p.num_inference_steps, p.nfe_per_chunk, p.nfe_per_action()) == (80, 159, 159 / 8)
    a, nfe = p.act(p.new_state(0), torch.randn(1, 5))
    assert int(nfe) == 159 and torch.isfinite(a).all()


def heun_algorithm_1(denoiser, x, sigmas):
    """EDM's Algorithm 1 with S_churn = 0, as the paper writes it; also counts the NFEs."""
    nfe = 0
    for t, t1 in zip(sigmas[:-1], sigmas[1:]):
        d = (x - denoiser(x, t)) / t
        x_next = x + (t1 - t) * d
        nfe += 1
        if t1 != 0:
            d1 = (x_next - denoiser(x_next, t1)) / t1
            x_next = x + (t1 - t) * (d + d1) / 2
            nfe += 1
        x = x_next
    return x, nfe


@pytest.mark.parametrize("start_scale, clip", [(1.0, True), (80.0, False)], ids=["reference", "algorithm-1"])
def test_one_nfe_at_a_time_is_algorithm_1_from_the_sessions_first_draw(start_scale, clip):
    """The default chain is Consistency Policy's teacher's (start at z, every D clipped);
    with start_scale = sigma_max and no clipping it is Algorithm 1 as written."""
    steps = 6
    p = make_edm(num_inference_steps=steps)
    p.start_scale, p.clip_denoiser = start_scale, clip
    with torch.no_grad():  # outputs large enough that some D leaves [-1, 1], so the clip acts
        for prm in list(p.model.parameters())[-2:]:
            prm.mul_(30)
    st = p.new_state(7)
    obs = torch.randn(1, 5)
    p.observe(st, obs)
    while bool(p.needs_forward(st)):
        p.forward(st)
    executed = torch.cat([p.pop_action(st) for _ in range(8)])
    z = noise.draw(torch.tensor([7]), torch.tensor([0]), (16, 3))  # the session's first draw, as DP's
    ref_st = p.new_state(7)
    p.observe(ref_st, obs)
    clips = []

    def denoiser(x, s):
        c_skip, c_out, c_in, c_noise = (v[:, None, None] for v in precondition(torch.tensor([s])))
        levels = network_levels(c_noise[:, 0, 0])[:, None].expand(-1, 16)
        d = c_skip * x + c_out * p.model(c_in * x, levels, ref_st.obs.flatten(1))
        clips.append(bool((d.abs() > 1).any()))
        return d.clamp(-1, 1) if clip else d

    with torch.no_grad():
        want, nfe = heun_algorithm_1(denoiser, start_scale * z, p.sigmas.tolist())
    assert nfe == 2 * steps - 1
    assert any(clips)  # the clip is exercised: some D falls outside [-1, 1]
    want = want.clamp(-1, 1)
    torch.testing.assert_close(executed, p.action_normalizer.unnormalize(want[0, 1:9]), rtol=1e-4, atol=1e-4)


def test_rows_at_different_nfes_of_their_chunks_batch_as_alone():
    """Session 3 is mid-step (its Euler NFE done, the correction next) when session 4 joins
    it fresh; each row's chunk is what it is alone."""
    p = make_edm(num_inference_steps=3)
    oa, ob = torch.randn(1, 5), torch.randn(1, 5)

    def alone(seed, obs):
        st = p.new_state(seed)
        p.observe(st, obs)
        while bool(p.needs_forward(st)):
            p.forward(st)
        return st.chunk

    a, b = p.new_state(3), p.new_state(4)
    p.observe(a, oa)
    p.observe(b, ob)
    for _ in range(3):
        p.forward(a)
    both = EDMState.stack([a, b])
    assert both.k.tolist() == [3, 0]
    for _ in range(2):
        p.forward(both)
    a, b = both.split()
    assert a.k.tolist() == [0] and int(a.queue_left) == 8  # finished: queued
    for _ in range(3):
        p.forward(b)
    torch.testing.assert_close(a.queue, alone(3, oa)[:, 1:9])
    torch.testing.assert_close(b.queue, alone(4, ob)[:, 1:9])


def test_same_seed_and_observations_act_identically_alone_and_batched():
    p = make_edm(num_inference_steps=4)
    obs = torch.randn(10, 5)
    runs = []
    for _ in range(2):
        st = p.new_state(5)
        runs.append(torch.cat([p.act(st, o[None])[0] for o in obs]))
    assert torch.equal(runs[0], runs[1])
    st = p.new_state([5, 9, 5])
    batched = torch.stack([p.act(st, torch.cat([o[None], torch.randn(1, 5), o[None]]))[0] for o in obs])
    # batched convolutions round differently from B = 1 in the last float32 bits
    torch.testing.assert_close(batched[:, 0], runs[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(batched[:, 2], runs[0], rtol=1e-4, atol=1e-4)
    assert not torch.allclose(batched[:, 1], runs[0], atol=1e-2)


def test_a_snapshot_restored_mid_step_acts_on_identically():
    p = make_edm(num_inference_steps=3)
    st = p.new_state(2)
    p.observe(st, torch.randn(1, 5))
    for _ in range(3):
        p.forward(st)
    twin = EDMState.from_tensors(st.to_tensors())
    assert set(st.to_tensors()) >= {"chunk", "deriv", "k", "queue", "queue_left"}
    for s in (st, twin):
        while bool(p.needs_forward(s)):
            p.forward(s)
    torch.testing.assert_close(twin.queue, st.queue, rtol=0, atol=0)


# -- training -------------------------------------------------------------------------------


def test_the_training_loss_is_edms_lambda_weighted_loss():
    cfg = PolicyConfig(kind="edm", obs_dim=5, action_dim=3, **SMALL)
    torch.manual_seed(0)
    model = build_model(cfg)
    g = torch.Generator().manual_seed(11)
    obs, a = torch.randn(6, 2, 5, generator=g), torch.rand(6, 16, 3, generator=g) * 2 - 1
    with torch.no_grad():
        loss = diffusion_loss(model, cfg, TrainConfig(), None, obs, a, torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the same draws: ln(sigma) per chunk, then the noise
    sigma = (-1.2 + 1.2 * torch.randn(6, generator=g)).exp()
    x = a + sigma[:, None, None] * torch.randn(a.shape, generator=g)
    c_skip, c_out, c_in, c_noise = (v[:, None, None] for v in precondition(sigma))
    with torch.no_grad():
        out = model(c_in * x, (25 * sigma.log())[:, None].expand(6, 16), obs.flatten(1))
    d = (c_skip * x + c_out * out).double()
    want = (loss_weight(sigma.double())[:, None, None] * (d - a.double()) ** 2).mean()
    assert float(loss) == pytest.approx(float(want), rel=1e-3)
    with pytest.raises(TrainError, match="loss_weight='min-snr' does not apply to DP-EDM"):
        diffusion_loss(model, cfg, TrainConfig(loss_weight="min-snr"), None, obs, a, torch.Generator())


def _episodes(n=8, T=40, seed=0):
    """Each episode's actions a line set by a constant the observation shows."""
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(n):
        c, t = rng.uniform(-1, 1), np.arange(T) / T
        obs = np.stack([np.full(T, c), t], 1).astype(np.float32)
        act = np.stack([c + 0.3 * t, -0.8 * c - 0.3 * t], 1).astype(np.float32)
        eps.append(Episode(obs=obs, actions=act))
    return eps


def _executed_error(pol, eps, n=32):
    """Mean |executed - demo| over ``n`` demo windows: each session sees the window's two
    observations, plans one chunk and executes its T_a actions."""
    rng = np.random.default_rng(1)
    ei, ti = rng.integers(0, len(eps), n), rng.integers(1, 30, n)
    st = pol.new_state(list(range(n)))
    for lag in (1, 0):
        pol.observe(st, torch.tensor(np.stack([eps[e].obs[t - lag] for e, t in zip(ei, ti)])))
    while bool(pol.needs_forward(st).any()):
        pol.forward(st)
    ta = pol.cfg.action_horizon
    got = torch.stack([pol.pop_action(st) for _ in range(ta)], 1).numpy()
    want = np.stack([eps[e].actions[t : t + ta] for e, t in zip(ei, ti)])
    return float(np.abs(got - want).mean())


def test_a_tiny_edm_fits_a_toy_dataset(tmp_path):
    """150 iterations (about 10 s on the shared 2-core machine): the loss on a fixed batch
    falls to well under half, and Heun-8 plans land near the demos' actions (measured:
    error 0.23 against the untrained network's 0.68, normalised range [-1, 1] is 2 wide in
    these raw units too)."""
    eps = _episodes()
    cfg = PolicyConfig(kind="edm", obs_dim=2, action_dim=2, task="toy", down_dims=(16, 32), step_embed_dim=16,
                       pred_horizon=8, action_horizon=4)
    tcfg = TrainConfig(iters=150, batch_size=32, lr=3e-3, warmup_steps=10, ckpt_every=0, precision="fp32",
                       ema_max_decay=0.9)
    out = tmp_path / "edm.pt"
    summary = train(cfg, tcfg, eps, out, device="cpu", progress=False, log=None)
    ck = load_checkpoint(out)
    assert ck.config == cfg and ck.provenance["buffer_use"] == {"skipped": "DP-EDM has no relay buffer"}
    losses = summary["losses"]
    assert np.mean(losses[-30:]) < 0.6 * np.mean(losses[:10])

    from rnrdp.train.loop import normalized_windows

    win, _, _ = normalized_windows(eps, cfg, tcfg, (ck.obs_normalizer, ck.action_normalizer))
    obs, act = win.gather(torch.arange(64))
    torch.manual_seed(tcfg.seed)
    start = build_model(cfg)  # the weights training started from
    trained = build_model(cfg)
    trained.load_state_dict(ck.weights)

    def fixed_loss(m):
        with torch.no_grad():
            return float(diffusion_loss(m, cfg, tcfg, None, obs, act, torch.Generator().manual_seed(5)))

    assert fixed_loss(trained) < 0.5 * fixed_loss(start)
    pol = load_policy(out, num_inference_steps=8)
    untrained = EDMPolicy(cfg, start, ck.obs_normalizer, ck.action_normalizer, num_inference_steps=8)
    err, err0 = _executed_error(pol, eps), _executed_error(untrained, eps)
    assert err < 0.5 * err0 and err < 0.35, (err, err0)


def test_the_compiled_graph_gives_the_modules_actions(tmp_path):
    from rnrdp_server.testing import make_checkpoint

    path = make_checkpoint(tmp_path / "e.pt", "edm", seed=4, task="tinyedm")
    graph, eager = load_policy(path, num_inference_steps=4), load_policy(path, num_inference_steps=4, compile=False)
    assert graph.compiled and not eager.compiled
    obs = torch.randn(9, 5)
    sg, se = graph.new_state([1, 2]), eager.new_state([1, 2])
    for o in obs:
        o2 = torch.stack([o, -o])
        torch.testing.assert_close(graph.act(sg, o2)[0], eager.act(se, o2)[0], rtol=1e-4, atol=1e-4)


# -- what it is served with, and what it refuses --------------------------------------------


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from rnrdp_server.testing import make_checkpoint

    d = tmp_path_factory.mktemp("edm")
    return {kind: make_checkpoint(d / f"tiny{kind}.pt", kind, seed=i, task=f"tiny{kind}")
            for i, kind in enumerate(["edm", "dp", "sdp", "cp", "rnrdp"])}


def _served(*ckpts, **models):
    from rnrdp_server.config import HttpConfig, ModelsConfig, ServerConfig
    from rnrdp_server.loading import load_served

    cfg = ServerConfig(ModelsConfig(list(ckpts), **models), http=HttpConfig("127.0.0.1:0"), device="cpu",
                       precision="fp32")
    return load_served(cfg)


def test_served_as_heun80_by_default_and_heun_n_on_request(tiny):
    from rnrdp_server.schemas import ModelInfo

    ms = _served(tiny["edm"], tiny["dp"], dp_samplers="ddim8")
    assert [m.name for m in ms] == ["tinyedm-edm-heun80", "tinydp-dp-ddim8"]  # --dp-samplers are DP's
    meta = ms[0].metadata()
    assert (meta["kind"], meta["sampler"], meta["num_inference_steps"], meta["first_act_nfe"]) == ("edm", "heun", 80, 159)
    assert meta["nfe_per_action"] == 159 / 8
    assert meta["description"].startswith("DP-EDM (Karras et al. 2022), Heun-80: 159 NFE per chunk")
    assert ModelInfo(**meta).kind == "edm"
    ms = _served(f"{tiny['edm']}:heun8", dp_action_horizons="8,1")  # like DP and CP: any T_a of its plan
    assert [m.name for m in ms] == ["tinyedm-edm-heun8", "tinyedm-edm-heun8-ta1"]
    assert ms[1].policy.net is ms[0].policy.net
    assert [(m.metadata()["action_horizon"], m.metadata()["nfe_per_action"]) for m in ms] == [(8, 15 / 8), (1, 15.0)]


@pytest.mark.parametrize("kind,sampler,msg", [
    ("edm", "ddim8", r":ddim8 does not apply to an edm checkpoint; it takes heunN \(heun80, heun8\)"),
    ("edm", "ddpm", r":ddpm does not apply to an edm checkpoint; it takes heunN"),
    ("edm", "cm1", r":cm1 does not apply to an edm checkpoint; it takes heunN"),
    ("edm", "ddim8-rtc", r":ddim8-rtc: async and rtc are Diffusion Policy executions; DP-EDM is served as it plans"),
    ("dp", "heun8", r":heun8 is DP-EDM's Heun sampler; a DP checkpoint takes ddpm or ddimN"),
    ("sdp", "heun8", r":heun8 does not apply to a sdp checkpoint; it takes ddpm or ddimN"),
    ("cp", "heun8", r":heun8 does not apply to a cp checkpoint; it takes cmN"),
    ("rnrdp", "heun8", r"an RNR-DP checkpoint takes no sampler \(got :heun8\)"),
])
def test_a_sampler_of_another_kind_is_one_spec_error_naming_it(tiny, kind, sampler, msg):
    from rnrdp_server.config import SpecError

    with pytest.raises(SpecError, match=msg) as e:
        _served(f"{tiny[kind]}:{sampler}")
    assert "\n" not in str(e.value)


def test_bad_heun_samplers_and_configs_are_one_line_errors(tiny):
    from rnrdp_server.config import SpecError, parse_sampler

    assert parse_sampler("heun80").suffix == "heun80" and parse_sampler("HEUN8").policy_kwargs() == {
        "sampler": "heun", "num_inference_steps": 8}
    with pytest.raises(SpecError, match="sampler 'heun0': a Heun chain needs at least 1 step"):
        parse_sampler("heun0")
    with pytest.raises(SpecError, match="sampler 'heun8-async': DP-EDM is served synchronously"):
        parse_sampler("heun8-async")
    with pytest.raises(SpecError, match="unknown sampler 'heun'"):
        parse_sampler("heun")
    with pytest.raises(ValueError, match="got sampler='ddim'"):
        make_edm(sampler="ddim")
    with pytest.raises(ValueError, match="at least 1 step, got 0"):
        make_edm(num_inference_steps=0)
    with pytest.raises(ConfigError, match="prediction_type='sample' .an edm network's target is fixed"):
        PolicyConfig(kind="edm", obs_dim=5, action_dim=3, prediction_type="sample")
    with pytest.raises(ConfigError, match="obs_horizon - 1 \\+ action_horizon = 17 > pred_horizon=16"):
        PolicyConfig(kind="edm", obs_dim=5, action_dim=3, action_horizon=16)

    from rnrdp_sim.inprocess import evaluate_checkpoint

    with pytest.raises(ValueError, match="is an edm checkpoint: it takes heunN .heun80, heun8., not 'ddim8'"):
        evaluate_checkpoint(tiny["edm"], sampler="ddim8", episodes=1, progress=False)
    with pytest.raises(ValueError, match="is a dp checkpoint: it takes ddpm or ddimN, not 'heun8'"):
        evaluate_checkpoint(tiny["dp"], sampler="heun8", episodes=1, progress=False)


def test_rnrdp_train_refuses_a_loss_weight_edm_does_not_have(capsys):
    from rnrdp.train.cli import main

    rc = main(["--data", "unused", "--task", "Relocate", "--policy", "edm", "--loss-weight", "min-snr",
               "--out", "unused.pt", "--device", "cpu"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "rnrdp-train: error: --loss-weight min-snr does not apply to --policy edm" in err


def test_served_over_http_it_acts_as_the_checkpoint(tiny):
    from rnrdp_client import PolicyClient, list_models
    from rnrdp_server.testing import ServerProcess

    srv = ServerProcess(["--ckpt", f"{tiny['edm']}:heun4", "--http", "127.0.0.1:0", "--torch-threads", "1",
                         "--precision", "fp32"]).start()
    try:
        by = {m["name"]: m for m in list_models(srv.http)}
        assert by["tinyedm-edm-heun4"]["kind"] == "edm"
        assert by["tinyedm-edm-heun4"]["description"].startswith("DP-EDM (Karras et al. 2022), Heun-4: 7 NFE")
        obs = np.random.default_rng(6).uniform(-2, 2, (17, 5)).astype(np.float32)
        with PolicyClient(srv.http, model="tinyedm-edm-heun4", seed=4) as pc:
            got, got_nfe = [], []
            for o in obs:
                got.append(pc.act(o))
                got_nfe.append(pc.last_timing["nfe"])
        assert got_nfe == [7] + [0] * 7 + [7] + [0] * 7 + [7]
        ref = load_policy(tiny["edm"], num_inference_steps=4)
        st = ref.new_state(4)
        want = [ref.act(st, torch.as_tensor(o)[None])[0][0].numpy() for o in obs]
        np.testing.assert_allclose(np.stack(got), np.stack(want), rtol=1e-4, atol=1e-5)
    finally:
        assert srv.stop() == 0, srv.log_tail()
