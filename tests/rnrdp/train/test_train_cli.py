"""``rnrdp-train`` as a new user meets it: defaults in --help, the warm-up warning, resume's
refusals and its start line, one-line errors, a Minari datasets root as --data, and plain
log lines under --no-progress (issue 12)."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint
from rnrdp.train import cli

TINY = ["--down-dims", "16,32,64", "--step-embed-dim", "16", "-f", "6", "--precision", "fp32", "--diag-windows", "0",
        "--batch-size", "8", "--device", "cpu", "--no-progress"]


def write_minari(ds, env_id: str, n: int = 3, T: int = 30, seed: int = 0) -> None:
    """A dataset in Minari's on-disk layout (``ds/data/main_data.hdf5`` + ``metadata.json``)."""
    rng = np.random.default_rng(seed)
    (ds / "data").mkdir(parents=True)
    with h5py.File(ds / "data" / "main_data.hdf5", "w") as h5:
        for i in range(n):
            g = h5.create_group(f"episode_{i}")
            g["observations"] = rng.normal(size=(T + 1, 3)).astype(np.float32)
            g["actions"] = rng.uniform(-1, 1, size=(T, 2)).astype(np.float32)
    (ds / "data" / "metadata.json").write_text(json.dumps({"env_spec": json.dumps({"id": env_id})}))


@pytest.fixture
def data(tmp_path):
    ds = tmp_path / "demos" / "toy-v0"
    write_minari(ds, "Toy-v0")
    return ds


def base(data, out, *extra):
    return ["--data", str(data), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out), *TINY, *extra]


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-train: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def test_help_names_each_default(capsys):
    with pytest.raises(SystemExit) as e:
        cli.parse_args(["--help"])
    assert e.value.code == 0
    text = re.sub(r"\s+", " ", capsys.readouterr().out)
    for flag, default in [("--size", "auto"), ("--device", "auto"),
                          ("--warmup-steps", "500"), ("--schedule", "mixture"), ("--p-linear", "0.4"),
                          ("--levels-per", "sample"), ("--seed", "0"), ("--ckpt-every", "1000"), ("--policy", "rnrdp"),
                          ("--precision", "auto"), ("--norm-min-range", "0.02"), ("--diag-windows", "256"),
                          ("--holdout-episodes", "0"), ("--log-every", "0")]:
        assert re.search(re.escape(flag) + r"\b.*?\(default: " + re.escape(default) + r"\)", text), flag
    # the size-set flags name both sizes' values
    for flag, cpu, paper in [("--iters", "12000", "10000"), ("--batch-size", "64", "256"), ("--lr", "5e-4", "1e-4")]:
        assert re.search(re.escape(flag) + r"\b.*?\(default: --size's, " + cpu + " cpu / " + paper + r" paper\)", text), flag


def test_every_option_has_help_and_shows_its_default():
    import argparse

    parser = cli.build_parser()
    fmt = cli.HelpFormatter("rnrdp-train")
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        assert a.help, a.option_strings
        if a.default is not None and a.default is not False:  # the rest (presets, flags that are off) say so in their help
            assert fmt._get_help_string(a).endswith("(default: %(default)s)"), a.option_strings


def test_short_run_scales_the_warmup_down_and_says_so(tmp_path, data, capsys):
    argv = base(data, tmp_path / "a.pt", "--iters", "20", "--warmup-steps", "500", "--lr", "1e-3", "--log-every", "1")
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    warn = [x for x in out.splitlines() if "warning" in x]
    assert len(warn) == 1, out
    assert "--iters 20 is shorter than --warmup-steps 500: warm-up scaled down to 2 steps" in warn[0]
    lrs = [float(x.split()[5]) for x in out.splitlines() if x.startswith("iter ")]
    assert len(lrs) == 20 and max(lrs) > 0.9e-3  # reaches --lr (unscaled it would peak at 20/500 of it)
    prov = load_checkpoint(tmp_path / "a.pt").provenance
    assert prov["warmup_steps_used"] == 2 and prov["train_config"]["warmup_steps"] == 500  # as asked, for --resume
    assert cli.main(base(data, tmp_path / "c.pt", "--iters", "3", "--warmup-steps", "500")) == 0
    assert "scaled down to 1 step " in capsys.readouterr().out  # iters // 10, at least 1
    assert load_checkpoint(tmp_path / "c.pt").provenance["warmup_steps_used"] == 1
    assert cli.main(base(data, tmp_path / "b.pt", "--iters", "3", "--warmup-steps", "2")) == 0
    assert "warning" not in capsys.readouterr().out


def test_resume_states_where_it_starts_and_refuses_to_rewind(tmp_path, data, capsys):
    out = tmp_path / "r.pt"
    assert cli.main(base(data, out, "--iters", "4", "--warmup-steps", "1")) == 0
    capsys.readouterr()
    rp = f"{out}.resume"
    assert cli.main(base(data, out, "--iters", "2", "--warmup-steps", "1", "--resume")) == 2
    assert one_line_error(capsys) == (
        f"rnrdp-train: error: {rp} is at iteration 4, --iters 2 would rewind it; pass --iters > 4"
    )
    assert load_checkpoint(out).provenance["iterations"] == 4  # nothing rewritten
    assert torch.load(rp, weights_only=True)["iter"] == 4
    # resuming a finished run (scripts that always pass --resume) trains nothing and succeeds
    assert cli.main(base(data, out, "--iters", "4", "--warmup-steps", "1", "--resume")) == 0
    assert "resuming from iteration 4 of 4" in capsys.readouterr().out
    assert load_checkpoint(out).provenance["iterations"] == 4
    assert cli.main(base(data, out, "--iters", "6", "--warmup-steps", "1", "--resume")) == 0
    printed = capsys.readouterr().out
    assert f"rnrdp-train: resuming from iteration 4 of 6 ({rp})" in printed.splitlines()
    assert load_checkpoint(out).provenance["iterations"] == 6


def test_resume_with_other_settings_names_only_the_differences(tmp_path, data, capsys):
    out = tmp_path / "s.pt"
    assert cli.main(base(data, out, "--iters", "2", "--warmup-steps", "1", "--lr", "5e-4")) == 0
    capsys.readouterr()
    argv = base(data, out, "--iters", "4", "--warmup-steps", "1", "--lr", "1e-3", "--resume")
    argv[argv.index("-f") + 1] = "4"
    assert cli.main(argv) == 2
    err = one_line_error(capsys)
    assert err.startswith(f"rnrdp-train: error: --resume: settings differ from {out}.resume: ")
    assert "buffer_size 6 (saved) vs 4 (now)" in err and "lr 0.0005 (saved) vs 0.001 (now)" in err
    assert "pass -f 6 --lr 0.0005 to continue it" in err
    assert "PolicyConfig" not in err and "warmup" not in err and "obs_dim" not in err
    # settings that may change on resume (precision, checkpoint period, diagnostic) do not count
    argv = base(data, out, "--iters", "3", "--warmup-steps", "1", "--lr", "5e-4", "--resume", "--ckpt-every", "7")
    assert cli.main(argv) == 0


def test_one_line_errors_for_missing_state_and_cuda(tmp_path, data, capsys, monkeypatch):
    assert cli.main(base(data, tmp_path / "none.pt", "--iters", "2", "--resume")) == 2
    assert "no training state at" in one_line_error(capsys)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = base(data, tmp_path / "c.pt", "--iters", "2")
    argv[argv.index("--device") + 1] = "cuda"
    assert cli.main(argv) == 2
    assert "CUDA is not available" in one_line_error(capsys)
    assert cli.main(base(data, tmp_path / "c.pt", "--iters", "2", "--log-every", "-1")) == 2
    assert "--log-every" in one_line_error(capsys)


def test_data_accepts_a_minari_datasets_root(tmp_path, capsys):
    root = tmp_path / "demos"
    write_minari(root / "rnrdp" / "toy" / "observed-v0", "Toy-v0")
    out = tmp_path / "m.pt"
    assert cli.main(base(root, out, "--iters", "1", "--warmup-steps", "1")) == 0
    picked = root / "rnrdp" / "toy" / "observed-v0"
    assert f"rnrdp-train: data: {picked} (the only Minari dataset under {root})" in capsys.readouterr().out
    assert load_checkpoint(out).provenance["data_file"] == str(picked)
    # another env's dataset beside it: --task's env id still picks one
    write_minari(root / "rnrdp" / "other" / "observed-v0", "Other-v0", seed=1)
    assert cli.main(base(root, out, "--iters", "1", "--warmup-steps", "1")) == 0
    assert "the only Minari dataset for Toy-v0 under" in capsys.readouterr().out
    # two for the same env: both named, nothing trained
    write_minari(root / "rnrdp" / "toy" / "timed-v0", "Toy-v0", seed=2)
    assert cli.main(base(root, tmp_path / "n.pt", "--iters", "1")) == 2
    err = one_line_error(capsys)
    assert "2 Minari datasets for Toy-v0" in err and "rnrdp/toy/observed-v0" in err and "rnrdp/toy/timed-v0" in err
    assert not (tmp_path / "n.pt").exists()


def test_no_progress_prints_periodic_plain_lines(tmp_path, data, capsys):
    assert cli.main(base(data, tmp_path / "p.pt", "--iters", "20", "--warmup-steps", "1")) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("iter ")]
    assert [x.split()[1] for x in lines] == [f"{i}/20" for i in range(2, 21, 2)]  # every 10%
    for x in lines:
        assert re.fullmatch(r"iter \d+/20 loss \d+\.\d{4} lr \d\.\de[-+]\d\d [\d.e+]+ it/s", x), x
    assert cli.main(base(data, tmp_path / "q.pt", "--iters", "7", "--warmup-steps", "1", "--log-every", "3")) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("iter ")]
    assert [x.split()[1] for x in lines] == ["3/7", "6/7", "7/7"]


# -- --size -------------------------------------------------------------------------------

def test_size_auto_follows_the_device():
    from rnrdp.config import TRAIN_SIZES

    assert cli.resolve_size("auto", "auto", False) == (TRAIN_SIZES["cpu"], "no CUDA")
    assert cli.resolve_size("auto", "auto", True) == (TRAIN_SIZES["paper"], "CUDA available")
    assert cli.resolve_size("auto", "cpu", True) == (TRAIN_SIZES["cpu"], "--device cpu")
    assert cli.resolve_size("auto", "cuda", False) == (TRAIN_SIZES["paper"], "--device cuda")
    assert cli.resolve_size("paper", "cpu", False) == (TRAIN_SIZES["paper"], "requested")
    assert cli.resolve_size("cpu", "cuda", True) == (TRAIN_SIZES["cpu"], "requested")


def size_argv(data, out, *extra):
    """No size-set flag but --iters and --batch-size (to keep the run tiny)."""
    return ["--data", str(data), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out), "--iters", "1",
            "--batch-size", "4", "--warmup-steps", "1", "--precision", "fp32", "--diag-windows", "0", "--no-progress",
            *extra]


def test_size_cpu_is_the_shipped_recipe_printed_first(tmp_path, data, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "cpu.pt"
    assert cli.main(size_argv(data, out)) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first == (
        "rnrdp-train: size cpu (no CUDA): UNet 32-64-128 + full-res skip, f = 24, min-SNR loss, batch 4, "
        "1 iterations, lr 5e-4, sample prediction; override any of them with its flag (given here: --batch-size, "
        "--iters)"
    )
    ck = load_checkpoint(out)
    c, t = ck.config, ck.provenance["train_config"]
    # scripts/train-shipped.sh: --down-dims 32,64,128 --full-res-skip --prediction-type sample --lr 5e-4,
    # and for RNR-DP -f 24 --loss-weight min-snr
    assert (c.buffer_size, c.down_dims, c.full_res_skip, c.prediction_type) == (24, (32, 64, 128), True, "sample")
    assert t["lr"] == 5e-4 and t["loss_weight"] == "min-snr"
    assert (t["iters"], t["batch_size"]) == (1, 4)  # the given flags win
    # DP keeps the uniform loss; a given --loss-weight wins and is listed
    assert cli.main(size_argv(data, tmp_path / "dp.pt", "--policy", "dp")) == 0
    assert load_checkpoint(tmp_path / "dp.pt").provenance["train_config"]["loss_weight"] == "uniform"
    capsys.readouterr()
    assert cli.main(size_argv(data, tmp_path / "u.pt", "--loss-weight", "uniform")) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert ", f = 24, batch 4," in first and "--loss-weight" in first, first
    assert load_checkpoint(tmp_path / "u.pt").provenance["train_config"]["loss_weight"] == "uniform"


def test_size_paper_and_explicit_flags_win(tmp_path, data, capsys):
    out = tmp_path / "paper.pt"
    argv = size_argv(data, out, "--size", "paper", "--policy", "dp", "--lr", "3e-4", "--full-res-skip")
    assert cli.main(argv) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(
        "rnrdp-train: size paper (requested): UNet 64-128-256 + full-res skip, T_p / T_a from the task preset, "
        "batch 4, 1 iterations, lr 3e-4, epsilon prediction; override any of them with its flag"
    ), first
    assert first.endswith("(given here: --[no-]full-res-skip, --batch-size, --iters, --lr)"), first
    ck = load_checkpoint(out)
    c = ck.config
    assert (c.down_dims, c.prediction_type, c.full_res_skip) == ((64, 128, 256), "epsilon", True)
    assert c.buffer_size == 32 and ck.provenance["train_config"]["lr"] == 3e-4  # DP: f stays the preset's
    # cpu with its skip turned off and f given
    out2 = tmp_path / "cpu2.pt"
    assert cli.main(size_argv(data, out2, "--size", "cpu", "--no-full-res-skip", "-f", "6")) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "size cpu (requested)" in x)
    assert "UNet 32-64-128, f = 6," in line  # the values this run uses, not the recipe's
    c2 = load_checkpoint(out2).config
    assert (c2.full_res_skip, c2.buffer_size, c2.down_dims) == (False, 6, (32, 64, 128))


def test_paper_size_says_the_preset_f():
    from rnrdp.config import TRAIN_SIZES, get_task

    line = cli.size_line(TRAIN_SIZES["paper"], "CUDA available", "rnrdp", get_task("Door").buffer_size, [])
    assert line == (
        "rnrdp-train: size paper (CUDA available): UNet 64-128-256, f = 74 (task preset), batch 256, "
        "10000 iterations, lr 1e-4, epsilon prediction; override any of them with its flag"
    )


def test_debug_shows_the_traceback(tmp_path, data, capsys):
    from rnrdp.config import ConfigError
    from rnrdp.train.loop import TrainError

    with pytest.raises(TrainError, match="no training state"):
        cli.main(base(data, tmp_path / "none.pt", "--iters", "2", "--resume", "--debug"))
    argv = base(data, tmp_path / "x.pt", "--iters", "2", "--debug")
    argv[argv.index("--task") + 1], argv[argv.index("--env-id") + 1] = "Nope", "Nope-v0"
    del argv[argv.index("--env-id"): argv.index("--env-id") + 2]
    with pytest.raises(ConfigError, match="unknown task"):
        cli.main(argv)
    capsys.readouterr()
    argv.remove("--debug")
    assert cli.main(argv) == 2
    assert "unknown task 'Nope'" in one_line_error(capsys)


def test_state_dropout_without_a_camera_is_a_one_line_error(tmp_path, data, capsys):
    assert cli.main(base(data, tmp_path / "s.pt", "--iters", "2", "--state-dropout", "0.3")) == 2
    err = one_line_error(capsys)
    assert "--state-dropout 0.3 applies to visual policies; this one has no camera" in err


def test_slot_decay_on_dp_is_a_one_line_error(tmp_path, data, capsys):
    assert cli.main(base(data, tmp_path / "s.pt", "--iters", "2", "--policy", "dp", "--slot-decay", "0.9")) == 2
    assert "--slot-decay 0.9 applies to RNR-DP's buffer slots" in one_line_error(capsys)


def test_relay_level_options_on_dp_and_a_chunk_that_does_not_divide_f_are_one_line_errors(tmp_path, data, capsys):
    argv = base(data, tmp_path / "s.pt", "--iters", "2", "--policy", "dp", "--schedule", "linear", "--p-linear", "0.3")
    assert cli.main(argv) == 2
    assert "--schedule linear, --p-linear 0.3 set RNR-DP's per-slot levels; DP draws its own" in one_line_error(capsys)
    assert cli.main(base(data, tmp_path / "c.pt", "--iters", "2", "--schedule", "chunkwise",
                         "--schedule-chunk", "4")) == 2
    assert "--schedule-chunk 4 must divide f = 6" in one_line_error(capsys)
    out = tmp_path / "ok.pt"
    assert cli.main(base(data, out, "--iters", "2", "--schedule", "chunkwise", "--schedule-chunk", "3")) == 0
    tc = load_checkpoint(out).provenance["train_config"]
    assert (tc["schedule"], tc["schedule_chunk"]) == ("chunkwise", 3)
