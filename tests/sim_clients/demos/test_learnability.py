"""The learnability check (``rnrdp-demos check``, ``rnrdp-demos adroit --check``) on a tiny
real Relocate demo set: an MLP regressor fitted for a few hundred iterations, run closed
loop in the real env on two held-out seeds beside the expert.  About 30 s on one core."""

import json
import math
import re

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
pytest.importorskip("minari")
pytest.importorskip("torch")

from rnrdp_sim.demos import adroit, cli, learnability  # noqa: E402

LINE = re.compile(
    r"learnability: MLP regressor (\d+)/(\d+) held-out seeds \((\d+)%\), expert (\d+)/(\d+); "
    r"fit mse (\S+), held-out mse (\S+) \(mean-action mse (\S+)\), (\d+) iterations in \d+ s"
)


@pytest.fixture(scope="module")
def demos_root(tmp_path_factory):
    """3 successful expert Relocate episodes (seeds 0-2) under a Minari datasets root."""
    root = tmp_path_factory.mktemp("demos")
    kept, st = adroit.collect("Relocate", n=3, seed=0, max_attempts=6, progress=False)
    assert len(kept) == 3
    adroit.write_dataset(kept, st["env"], adroit.dataset_id_for("Relocate"), str(root), "Relocate")
    return root


def test_check_fits_and_runs_closed_loop(demos_root):
    r = learnability.check_learnability(demos_root, "Relocate", minutes=0.5, max_iters=300,
                                        seeds=[7000, 7001], progress=False)
    for key in ("successes", "episodes", "success_rate", "expert_successes", "expert_episodes",
                "fit_mse", "heldout_mse", "mean_mse", "iterations", "seconds"):
        assert key in r, key
    assert r["episodes"] == 2 and r["expert_episodes"] == 2
    assert 0 <= r["successes"] <= 2 and 0 <= r["expert_successes"] <= 2
    assert r["train_episodes"] == 2 and r["heldout_episodes"] == 1 and r["transitions"] == 1200
    assert r["iterations"] == 300 and r["seconds"] > 0
    assert math.isfinite(r["fit_mse"]) and math.isfinite(r["heldout_mse"])
    # it learned something: well below predicting the mean action
    assert r["fit_mse"] < 0.2 * r["mean_mse"]
    assert r["expert"] == adroit.TASKS["Relocate"]["expert"]
    assert LINE.fullmatch(learnability.format_result(r))


def test_check_is_repeatable(demos_root):
    kw = dict(minutes=None, max_iters=30, seeds=[], expert=False, progress=False)
    a = learnability.check_learnability(demos_root, "Relocate", **kw)
    b = learnability.check_learnability(demos_root, "Relocate", **kw)
    c = learnability.check_learnability(demos_root, "Relocate", seed=1, **kw)
    assert (a["fit_mse"], a["heldout_mse"]) == (b["fit_mse"], b["heldout_mse"])
    assert a["fit_mse"] != c["fit_mse"]
    assert a["episodes"] == 0 and a["expert_successes"] is None


def test_check_subcommand_prints_the_line(demos_root, capsys, tmp_path):
    out_json = tmp_path / "r.json"
    rc = cli.main(["check", "--data", str(demos_root), "--iters", "100", "--seeds", "7000:7001",
                   "--no-progress", "--json", str(out_json)])  # task found from the root
    assert rc == 0
    m = LINE.search(capsys.readouterr().out)
    assert m and m.group(2) == "1" and m.group(5) == "1" and m.group(9) == "100"
    assert json.loads(out_json.read_text())["task"] == "Relocate"


def test_adroit_check_flag_runs_after_writing(tmp_path, capsys):
    rc = cli.main(["adroit", "--env", "Relocate", "--n", "2", "--seed", "0", "--out", str(tmp_path),
                   "--no-progress", "--check", "--check-minutes", "0.05", "--check-seeds", "7000"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "wrote 2 successful episodes" in out
    m = LINE.search(out)
    assert m and m.group(2) == "1" and int(m.group(1)) <= 1


@pytest.mark.parametrize("argv, msg", [
    (["--data", "{tmp}/missing"], "no such file"),
    (["--data", "{root}", "--seeds", "5:x"], "seeds must be"),
    (["--data", "{root}", "--expert-class", "nowhere:Expert"], "not an importable"),
])
def test_check_errors_are_one_line(demos_root, tmp_path, capsys, argv, msg):
    argv = [a.format(tmp=tmp_path, root=demos_root) for a in argv]
    assert cli.main(["check", *argv, "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert msg in err and "\n" not in err and "Traceback" not in err


def test_recorded_expert_and_split(tmp_path):
    d = tmp_path / "ds" / "data"
    d.mkdir(parents=True)
    (d / "metadata.json").write_text(json.dumps(
        {"algorithm_name": "observed-state expert rnrdp_sim.demos.adroit_relocate:RelocateExpert",
         "code_permalink": "rnrdp: sim_clients/demos/adroit.py (rnrdp_sim.demos.adroit)"}))
    assert learnability.recorded_expert(tmp_path / "ds") == "rnrdp_sim.demos.adroit_relocate:RelocateExpert"
    (d / "metadata.json").write_text(json.dumps({"code_permalink": "(rnrdp_sim.demos.adroit)"}))
    assert learnability.recorded_expert(tmp_path / "ds") is None
    tr, he = learnability.split_episodes(100, 0.1, seed=0)
    assert len(he) == 10 and len(tr) == 90 and not set(tr) & set(he)
    np.testing.assert_array_equal(he, learnability.split_episodes(100, 0.1, seed=0)[1])
    assert learnability.parse_seeds("7000:7003") == [7000, 7001, 7002]
    assert learnability.parse_seeds("1,5") == [1, 5]
