"""Training options end to end on a tiny model: the normaliser floor, --precision, and the
buffer-use diagnostic."""

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint, load_policy
from rnrdp.config import ConfigError, PolicyConfig, TrainConfig
from rnrdp.data import Episode
from rnrdp.train import cli
from rnrdp.train.diagnostics import IGNORES_BUFFER_RATIO, _derangement, buffer_sensitivity, run_diagnostic
from rnrdp.train.device import cpu_bf16_flags, resolve_precision
from rnrdp.train.loop import TrainError, diffusion_loss, train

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


def _train(tmp_path, name="m.pt", kind="rnrdp", log=None, **tkw):
    cfg = PolicyConfig(kind=kind, obs_dim=3, action_dim=3, action_horizon=4, **TINY)
    tcfg = TrainConfig(**{**dict(iters=3, batch_size=8, warmup_steps=1, ckpt_every=0, diag_windows=0), **tkw})
    out = tmp_path / name
    return out, train(cfg, tcfg, toy_episodes(), out, device="cpu", progress=False, log=log)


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
            "--warmup-steps", "1", "--precision", "fp32", "--diag-windows", "0"]
    assert cli.main([*base, "--iters", "2", "--norm-min-range", "0"]) == 0
    assert load_checkpoint(out).obs_normalizer.min_range is None
    capsys.readouterr()
    assert cli.main([*base, "--iters", "3", "--resume"]) == 2  # default floor 0.02 vs a file trained without
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-train: error: --resume:") and "--norm-min-range 0" in err and "\n" not in err
    assert cli.main([*base, "--iters", "3", "--resume", "--norm-min-range", "0"]) == 0
    assert cli.main([*base, "--iters", "1", "--norm-min-range", "-1"]) == 2
    assert "norm_min_range" in capsys.readouterr().err
    # the diagnostic on its own, on the checkpoint's own demos
    from rnrdp.train import diagnostics

    assert diagnostics.main(["--ckpt", str(out), "--data", str(path), "-n", "16"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("buffer use: action change ") and "16 windows of the last 1 episode of" in printed
    assert ", trained on)" in printed


def test_train_config_validates_the_floor():
    with pytest.raises(ConfigError, match="norm_min_range"):
        TrainConfig(norm_min_range=0.0)


# -- --precision --------------------------------------------------------------------------

def test_auto_precision_follows_the_cpu_flags():
    cpu = torch.device("cpu")
    amx = "processor : 0\nflags\t\t: fpu sse avx512f amx_bf16 amx_tile avx512_bf16\n"
    plain = "processor : 0\nflags\t\t: fpu sse avx2 avx512f\n"
    assert cpu_bf16_flags(amx) == ["amx_bf16", "avx512_bf16"] and cpu_bf16_flags(plain) == []
    assert resolve_precision("auto", cpu, amx)[0] == "bf16"
    assert "AMX-BF16" in resolve_precision("auto", cpu, amx)[1]
    assert resolve_precision("auto", cpu, plain)[0] == "fp32"
    assert resolve_precision("auto", cpu, "")[0] == "fp32"  # no flags line (not Linux)
    assert resolve_precision("bf16", cpu, plain) == ("bf16", "requested")
    assert resolve_precision("fp32", cpu, amx) == ("fp32", "requested")
    with pytest.raises(ConfigError, match="precision"):
        TrainConfig(precision="fp16")


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_forward_runs_in_the_requested_precision_and_the_loss_is_fp32(precision):
    from rnrdp.policy import build_model
    from rnrdp.schedule import make_schedule

    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=3, **TINY)
    model = build_model(cfg)
    seen = []
    model.final[1].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    loss = diffusion_loss(model, cfg, TrainConfig(), make_schedule(6), torch.randn(4, 2, 3), torch.rand(4, 6, 3) * 2 - 1,
                          torch.Generator().manual_seed(0), precision)
    assert seen == [torch.bfloat16 if precision == "bf16" else torch.float32]
    assert loss.dtype == torch.float32
    loss.backward()
    assert all(p.grad.dtype == torch.float32 for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_both_precisions_train_and_save_fp32_loadable_checkpoints(tmp_path, precision):
    lines = []
    out, summary = _train(tmp_path, precision=precision, iters=4, ckpt_every=2, log=lines.append)
    assert summary["precision"] == precision
    assert lines[0].startswith(f"rnrdp-train: precision {precision} (requested)")
    assert np.isfinite(summary["losses"]).all()
    ck = load_checkpoint(out)
    assert ck.provenance["precision"] == precision and ck.provenance["train_config"]["precision"] == precision
    assert all(v.dtype == torch.float32 for v in ck.weights.values() if v.dtype.is_floating_point)  # EMA weights
    st = torch.load(out.with_name(out.name + ".resume"), weights_only=True)
    assert all(v.dtype == torch.float32 for v in st["model"].values() if v.dtype.is_floating_point)  # master weights
    assert all(v.dtype == torch.float32 for v in st["ema"]["shadow"].values() if v.dtype.is_floating_point)
    moments = [t for s in st["optimizer"]["state"].values() for k, t in s.items() if k in ("exp_avg", "exp_avg_sq")]
    assert moments and all(t.dtype == torch.float32 for t in moments)
    pol = load_policy(out)
    a, _ = pol.act(pol.new_state(0), torch.zeros(1, 3))
    assert a.dtype == torch.float32 and torch.isfinite(a).all()


def test_auto_resolves_and_is_recorded(tmp_path):
    out, summary = _train(tmp_path, precision="auto")
    expected = "bf16" if cpu_bf16_flags() else "fp32"
    assert summary["precision"] == expected
    ck = load_checkpoint(out)
    assert ck.provenance["precision"] == expected and ck.provenance["train_config"]["precision"] == "auto"


# -- buffer-use diagnostic ----------------------------------------------------------------

class ObsOnly(torch.nn.Module):
    """Ignores its buffer: the output is a function of the observations alone."""

    def __init__(self, f, ca, co):
        super().__init__()
        self.lin = torch.nn.Linear(co, ca)
        self.f = f

    def forward(self, actions, levels, obs_cond):
        return torch.tanh(self.lin(obs_cond))[:, None].expand(-1, self.f, -1)


class CancelsBuffer(ObsOnly):
    """Epsilon prediction that cancels the buffer exactly: x0 = g(obs) whatever the buffer holds."""

    def __init__(self, f, ca, co):
        super().__init__(f, ca, co)
        from rnrdp.schedule import make_schedule

        self.ab = make_schedule(f).alphas_cumprod

    def forward(self, actions, levels, obs_cond):
        ab = self.ab[levels][..., None]
        return (actions - ab.sqrt() * super().forward(actions, levels, obs_cond)) / (1 - ab).sqrt()


class Copies(torch.nn.Module):
    """Sample prediction that returns its input: the action is the buffer's slot 0."""

    def forward(self, actions, levels, obs_cond):
        return actions


def _windows(cfg, n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, cfg.obs_horizon, cfg.obs_dim, generator=g) * 2 - 1,
            torch.rand(n, cfg.buffer_size, cfg.action_dim, generator=g) * 2 - 1)


def test_derangement_moves_every_window():
    for n in (2, 3, 17, 256):
        p = _derangement(n, torch.Generator().manual_seed(n))
        assert sorted(p.tolist()) == list(range(n)) and bool((p != torch.arange(n)).all())


@pytest.mark.parametrize("model_cls,prediction_type", [(ObsOnly, "sample"), (CancelsBuffer, "epsilon")])
def test_a_network_that_ignores_its_buffer_scores_zero_and_warns(model_cls, prediction_type):
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=4, buffer_size=8, prediction_type=prediction_type)
    torch.manual_seed(0)
    obs, act = _windows(cfg)
    use = buffer_sensitivity(model_cls(8, 4, 6), cfg, obs, act, n=32)
    assert use.n == 32
    assert use.buffer_change < 1e-5 and use.obs_change > 0.05
    assert use.ratio < IGNORES_BUFFER_RATIO and use.ignores_buffer
    assert "ignores its relay buffer" in use.warning()


def test_a_network_that_copies_its_buffer_scores_high():
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=4, buffer_size=8, prediction_type="sample")
    obs, act = _windows(cfg)
    use = buffer_sensitivity(Copies(), cfg, obs, act)
    assert use.n == 64 and use.buffer_change > 0.3 and use.obs_change == 0.0
    assert use.ratio == float("inf") and not use.ignores_buffer and use.warning() is None
    assert use.to_dict()["ratio"] is None and use.to_dict()["ignores_buffer"] is False


def test_run_diagnostic_lines_and_dp_skip():
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=3, buffer_size=6, prediction_type="sample")
    from rnrdp.normalizer import MinMaxNormalizer

    on = MinMaxNormalizer.fit(torch.randn(50, 3))
    an = MinMaxNormalizer.fit(torch.rand(50, 3) * 2 - 1)
    entry, lines = run_diagnostic(ObsOnly(6, 3, 6), cfg, toy_episodes(2), on, an, windows="windows of 2 toys")
    assert entry["ignores_buffer"] and len(lines) == 2
    assert lines[0].startswith("buffer use: action change ") and "when the observations are (ratio" in lines[0]
    assert "60 windows of 2 toys" in lines[0] and lines[1].startswith("WARNING")
    entry, lines = run_diagnostic(ObsOnly(6, 3, 6), cfg.replace(kind="dp"), toy_episodes(2), on, an, windows="x")
    assert "skipped" in entry and lines == ["buffer use: skipped (Diffusion Policy has no relay buffer)"]


def test_training_ends_with_the_buffer_use_line_and_provenance(tmp_path):
    lines = []
    out, summary = _train(tmp_path, precision="fp32", iters=3, diag_windows=40, log=lines.append)
    use = summary["buffer_use"]
    assert use["n"] == 30  # the last episode (10% of 6, at least 1) has 30 windows
    for k in ("buffer_change", "obs_change", "ratio"):
        assert np.isfinite(use[k]) and use[k] >= 0, use
    line = next(x for x in lines if x.startswith("buffer use:"))
    assert f"action change {use['buffer_change']:.3g} when the buffer is swapped" in line
    assert "windows of the last 1 training episode, not held out" in line
    assert load_checkpoint(out).provenance["buffer_use"] == use


def test_held_out_episodes_are_not_trained_on(tmp_path):
    lines = []
    out, summary = _train(tmp_path, precision="fp32", diag_windows=256, holdout_episodes=2, log=lines.append)
    ck = load_checkpoint(out)
    assert ck.provenance["num_episodes"] == 4 and ck.provenance["holdout_episodes"] == 2
    assert ck.provenance["num_samples"] == 4 * 30 and summary["buffer_use"]["n"] == 60
    assert any("60 windows of 2 held-out episodes" in x for x in lines)
    with pytest.raises(TrainError, match="no episodes to train on"):
        _train(tmp_path, precision="fp32", holdout_episodes=6)
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=3, action_horizon=4, **TINY)
    tcfg = TrainConfig(iters=5, batch_size=8, warmup_steps=1, diag_windows=0, precision="fp32", holdout_episodes=1)
    with pytest.raises(TrainError, match="--holdout-episodes 2"):  # the stream walks other windows
        train(cfg, tcfg, toy_episodes(), out, device="cpu", resume=True, progress=False, log=None)


def test_dp_training_notes_the_skip(tmp_path):
    lines = []
    out, summary = _train(tmp_path, kind="dp", precision="fp32", diag_windows=16, log=lines.append)
    assert load_checkpoint(out).provenance["buffer_use"] == {"skipped": "Diffusion Policy has no relay buffer"}
    assert "buffer use: skipped (Diffusion Policy has no relay buffer)" in lines


# -- --loss-weight ------------------------------------------------------------------------

def test_min_snr_weights_cap_the_clean_slots_and_fade_the_noisy_ones():
    from rnrdp.schedule import make_schedule
    from rnrdp.train.loop import min_snr_weights

    s = make_schedule(32)
    levels = torch.arange(32).expand(2, 32)
    w = min_snr_weights(s, levels, "sample", 5.0)
    assert w.shape == (2, 32)
    assert torch.allclose(w.mean(), torch.tensor(1.0), atol=1e-5)  # normalised to the uniform scale
    snr = s.alphas_cumprod / (1 - s.alphas_cumprod)
    capped = snr >= 5.0
    assert capped[0] and not capped[-1]
    assert torch.allclose(w[0, capped], w[0, 0].expand(int(capped.sum())))  # every capped level weighs the same
    assert w[0, -1] < 1e-3 * w[0, 0]  # the tail slot, nearly pure noise, barely counts
    assert (w[0, 1:] <= w[0, :-1] + 1e-6).all()
    # epsilon: x0-equivalent weighting, so it rises towards the noisy end instead
    we = min_snr_weights(s, levels, "epsilon", 5.0)
    assert we[0, -1] > we[0, 0] and torch.allclose(we.mean(), torch.tensor(1.0), atol=1e-5)
    # v: the same x0 weighting divided by SNR + 1 (a v error is an x0 error times sqrt(SNR + 1))
    wv = min_snr_weights(s, levels, "v_prediction", 5.0)
    ratio = (w / wv)[0] * (snr.clamp(max=5.0) / (snr + 1)) / snr.clamp(max=5.0)
    assert torch.allclose(ratio / ratio[0], torch.ones(32), atol=1e-4)
    assert torch.allclose(wv.mean(), torch.tensor(1.0), atol=1e-5)


def test_min_snr_loss_is_the_weighted_mse_and_trains(tmp_path):
    from rnrdp.policy import build_model
    from rnrdp.schedule import make_schedule
    from rnrdp.train.loop import min_snr_weights

    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=3, prediction_type="sample", **TINY)
    model = build_model(cfg)
    obs, act = torch.randn(4, 2, 3), torch.rand(4, 6, 3) * 2 - 1
    args = (model, cfg)
    uni = diffusion_loss(*args, TrainConfig(), make_schedule(6), obs, act, torch.Generator().manual_seed(1))
    msnr = diffusion_loss(*args, TrainConfig(loss_weight="min-snr"), make_schedule(6), obs, act,
                          torch.Generator().manual_seed(1))
    assert not torch.isclose(uni, msnr)
    # the same levels and noise by hand: the weighted mean of the squared errors
    gen = torch.Generator().manual_seed(1)
    from rnrdp.schedule import add_noise
    from rnrdp.train.levels import rnrdp_levels

    tc = TrainConfig()
    levels = rnrdp_levels(4, 6, tc.schedule, tc.p_linear, tc.levels_per, gen)
    noise = torch.randn(act.shape, generator=gen)
    with torch.no_grad():
        pred = model(add_noise(make_schedule(6), act, noise, levels), levels, obs.flatten(1))
    w = min_snr_weights(make_schedule(6), levels, "sample", 5.0)
    assert torch.isclose(msnr, ((pred - act) ** 2 * w[..., None]).mean(), rtol=1e-5)
    with pytest.raises(ConfigError, match="loss_weight"):
        TrainConfig(loss_weight="snr")
    with pytest.raises(ConfigError, match="snr_gamma"):
        TrainConfig(snr_gamma=0.0)
    out, summary = _train(tmp_path, loss_weight="min-snr", iters=3)
    assert load_checkpoint(out).provenance["train_config"]["loss_weight"] == "min-snr"


def test_slot_decay_weights_the_slots_nearest_execution(tmp_path):
    """--slot-decay D: slot j's squared error weighs D**j (mean 1), on top of min-SNR; DP and
    an out-of-range D are refused."""
    from rnrdp.policy import build_model
    from rnrdp.schedule import add_noise, make_schedule
    from rnrdp.train.levels import rnrdp_levels
    from rnrdp.train.loop import min_snr_weights, slot_weights

    w = slot_weights(6, 0.5)
    assert torch.allclose(w.mean(), torch.tensor(1.0)) and torch.allclose(w[1:] / w[:-1], torch.full((5,), 0.5))
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=3, prediction_type="sample", **TINY)
    model = build_model(cfg)
    obs, act = torch.randn(4, 2, 3), torch.rand(4, 6, 3) * 2 - 1
    tc = TrainConfig(loss_weight="min-snr", slot_decay=0.5)
    got = diffusion_loss(model, cfg, tc, make_schedule(6), obs, act, torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(1)
    levels = rnrdp_levels(4, 6, tc.schedule, tc.p_linear, tc.levels_per, gen)
    noise = torch.randn(act.shape, generator=gen)
    with torch.no_grad():
        pred = model(add_noise(make_schedule(6), act, noise, levels), levels, obs.flatten(1))
    want = ((pred - act) ** 2 * (min_snr_weights(make_schedule(6), levels, "sample", 5.0) * w)[..., None]).mean()
    assert torch.isclose(got, want, rtol=1e-5)
    plain = diffusion_loss(model, cfg, TrainConfig(loss_weight="min-snr"), make_schedule(6), obs, act,
                           torch.Generator().manual_seed(1))
    assert not torch.isclose(got, plain)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="slot_decay"):
            TrainConfig(slot_decay=bad)
    out, _ = _train(tmp_path, slot_decay=0.9)
    assert load_checkpoint(out).provenance["train_config"]["slot_decay"] == 0.9


def test_p_ladder_trains_on_the_laddering_patterns_and_leaves_the_stream_alone_at_0():
    from rnrdp.train.levels import rnrdp_levels

    def draw(p, seed=3):
        return rnrdp_levels(4000, 8, "mixture", 0.4, "sample", torch.Generator().manual_seed(seed), p)

    base = rnrdp_levels(4000, 8, "mixture", 0.4, "sample", torch.Generator().manual_seed(3))
    assert torch.equal(draw(0.0), base)  # off: the same random stream as before the option
    lad = draw(0.5)
    j = torch.arange(8)
    w = lad.min(1).values
    is_pattern = (lad == torch.maximum(j, w[:, None])).all(1) & (w >= 1)
    share = is_pattern.float().mean().item()
    assert 0.45 < share < 0.56, share  # 0.5 asked, plus the rare random row that looks like one
    assert set(w[is_pattern].tolist()) == set(range(1, 8))  # every warm-up step's pattern, w = 1..7
    assert (lad[is_pattern, -1] == 7).all()
    with pytest.raises(ConfigError, match="p_ladder"):
        TrainConfig(p_ladder=1.5)


def test_chunkwise_levels_are_one_per_chunk_ladder_or_independent_and_chunk_1_is_a_mixture():
    from rnrdp.train.levels import rnrdp_levels

    lv = rnrdp_levels(4000, 24, "chunkwise", 0.4, "sample", torch.Generator().manual_seed(0), chunk=8)
    chunks = lv.view(4000, 3, 8)
    assert (chunks == chunks[..., :1]).all()  # one level per chunk of 8 slots
    c = chunks[..., 0]
    ladder = (c[:, 1] - c[:, 0] == 8) & (c[:, 2] - c[:, 1] == 8) & (c[:, 0] < 8)
    assert 0.38 < ladder.float().mean().item() < 0.45, ladder.float().mean()  # 0.4, plus rare look-alikes
    assert set(c[~ladder].flatten().tolist()) == set(range(24))  # the rest: any level per chunk
    # chunk 1: the ladder is 0..f-1 itself, so the scheme is the linear / random mixture
    one = rnrdp_levels(4000, 24, "chunkwise", 0.4, "sample", torch.Generator().manual_seed(0), chunk=1)
    is_linear = (one == torch.arange(24)).all(1).float().mean().item()
    assert 0.37 < is_linear < 0.43 and not (one.view(4000, 3, 8) == one.view(4000, 3, 8)[..., :1]).all()
    with pytest.raises(ValueError, match=r"chunk \(5\) must divide f \(24\)"):
        rnrdp_levels(4, 24, "chunkwise", 0.4, "sample", chunk=5)
    with pytest.raises(ConfigError, match="schedule_chunk=0"):
        TrainConfig(schedule="chunkwise", schedule_chunk=0)
    with pytest.raises(ConfigError, match="schedule='chunk'"):
        TrainConfig(schedule="chunk")
