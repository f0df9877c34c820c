"""bench/edm_start.py on a real (tiny) DP-EDM checkpoint and real D4RL-format demos."""

import re

import h5py
import numpy as np
import pytest


@pytest.fixture
def files(tmp_path):
    from rnrdp_server.testing import make_checkpoint

    rng = np.random.default_rng(0)
    n = 120
    demos = tmp_path / "toy.hdf5"
    with h5py.File(demos, "w") as h5:
        h5["observations"] = rng.normal(size=(n, 5)).astype(np.float32)
        h5["actions"] = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
        terminals = np.zeros(n, bool)
        terminals[[39, 79]] = True
        h5["terminals"] = terminals
        h5["timeouts"] = np.eye(1, n, n - 1, dtype=bool)[0]
    return {"demos": str(demos), "edm": make_checkpoint(tmp_path / "e.pt", "edm"),
            "dp": make_checkpoint(tmp_path / "d.pt", "dp", seed=1)}


def test_every_start_and_clip_and_the_denoiser_error_are_printed(files, bench_script, capsys):
    mod = bench_script("edm_start")
    assert mod.main(["--ckpt", files["edm"], "--data", files["demos"], "--steps", "3", "-n", "16",
                     "--dp", files["dp"] + ":ddim2"]) == 0
    out = capsys.readouterr().out
    rows = dict(re.findall(r"heun3\s+(.+?)\s+chunk mse ([0-9.e+-]+)", out))
    assert set(rows) == {"reference", "start z, no clip", "start sigma_max z, clip", "algorithm-1"}
    assert "(1x the reference)" in out
    mse = {k: float(v) for k, v in rows.items()}
    assert all(np.isfinite(list(mse.values())))
    assert mse["algorithm-1"] != mse["reference"]  # the two chains start differently
    assert re.search(r"d\.pt:ddim2: chunk mse [0-9.]+", out)
    errs = re.findall(r"sigma ([0-9.e-]+)\s+([0-9.e+-]+)", out)
    assert [float(s) for s, _ in errs] == list(mod.SIGMAS)
    assert all(float(e) >= 0 for _, e in errs)


def test_a_checkpoint_of_another_kind_is_a_one_line_error(files, bench_script, capsys):
    mod = bench_script("edm_start")
    assert mod.main(["--ckpt", files["dp"], "--data", files["demos"]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not DP-EDM" in err
