"""``rnrdp-client --ckpt``: in-process, batched, lock-step evaluation of a checkpoint.

The in-process path must give exactly what the served path gives for the same seeds: a
session's actions are a function of its seed and observations, not of the batch or the
transport."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("torch")

from rnrdp_sim.inprocess import evaluate_checkpoint, parse_ckpt_arg  # noqa: E402

from .conftest import run_cli, start_server  # noqa: E402


def test_parse_ckpt_arg():
    assert parse_ckpt_arg("a/b.pt") == ("a/b.pt", None)
    assert parse_ckpt_arg("a/b.pt:ddim8") == ("a/b.pt", "ddim8")
    assert parse_ckpt_arg("C:/x/b.pt") == ("C:/x/b.pt", None)


def test_inprocess_matches_the_server_and_batching_changes_nothing(ckpt_dir, server, tmp_path):
    ckpt = ckpt_dir / "relocate.pt"
    whole = evaluate_checkpoint(str(ckpt), "Relocate", episodes=3, seed=40, max_steps=25, progress=False)
    ones = evaluate_checkpoint(str(ckpt), "Relocate", episodes=3, seed=40, max_steps=25, batch=1, progress=False)
    assert whole.episodes == 3 and len(whole.returns) == 3
    # batch of 3 vs three batches of 1: the same episodes up to float rounding in the batched matmuls
    assert whole.returns == pytest.approx(ones.returns, rel=1e-5)
    r = run_cli(["--env", "Relocate", "--server", server.http, "--model", "relocate", "--episodes", "3",
                 "--seed", "40", "--max-steps", "25", "--no-plots", "--no-progress", "--out", str(tmp_path / "srv")])
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((tmp_path / "srv" / "report.json").read_text())
    served = [e["return"] for e in rep["runs"][0]["episodes"]]
    assert served == pytest.approx(whole.returns, rel=1e-5)


def test_cli_prints_one_line_and_writes_json(ckpt_dir, tmp_path):
    out = tmp_path / "r.json"
    r = run_cli(["--ckpt", f"{ckpt_dir / 'relocate_dp.pt'}:ddim8", "--episodes", "2", "--max-steps", "20",
                 "--no-progress", "--json", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "relocate-dp-ddim8 on AdroitHandRelocate-v1: success" in r.stdout
    d = json.loads(out.read_text())
    assert d["episodes"] == 2 and 0 <= d["successes"] <= 2 and d["nfe_per_action"] == pytest.approx(1.0)


def test_cli_errors_are_one_line(ckpt_dir, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    for args in (["--ckpt", str(bad)], ["--ckpt", f"{ckpt_dir / 'relocate.pt'}:ddim8"],
                 ["--ckpt", f"{ckpt_dir / 'relocate_dp.pt'}:fast"]):
        r = run_cli(args + ["--episodes", "1", "--max-steps", "2", "--no-progress"])
        assert r.returncode != 0
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "Dense" not in ln]
        assert len(lines) == 1 and lines[0].startswith("rnrdp-client: "), r.stderr


def test_action_horizon_is_the_servers_dp_action_horizon(ckpt_dir, tmp_path):
    """``--action-horizon 1`` in process gives the episodes of ``rnrdp-serve --dp-action-horizon 1``."""
    ckpt = str(ckpt_dir / "relocate_dp.pt")
    kw = dict(episodes=2, seed=40, max_steps=25, progress=False, sampler="ddim8")
    own = evaluate_checkpoint(ckpt, "Relocate", **kw)
    one = evaluate_checkpoint(ckpt, "Relocate", action_horizon=1, **kw)
    assert (own.model, one.model) == ("relocate-dp-ddim8", "relocate-dp-ddim8-ta1")
    assert one.returns != pytest.approx(own.returns, rel=1e-3)  # re-planning every step changes the episodes
    assert one.nfe_per_action == pytest.approx(8.0) and own.nfe_per_action < 8.0
    srv = start_server({"dp": ckpt_dir / "relocate_dp.pt"}, extra=["--dp-action-horizon", "1"])
    try:
        r = run_cli(["--env", "Relocate", "--server", srv.http, "--model", "dp", "--episodes", "2", "--seed", "40",
                     "--max-steps", "25", "--no-plots", "--no-progress", "--out", str(tmp_path / "srv")])
    finally:
        srv.stop()
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((tmp_path / "srv" / "report.json").read_text())
    assert [e["return"] for e in rep["runs"][0]["episodes"]] == pytest.approx(one.returns, rel=1e-5)
    for args, why in (([f"{ckpt_dir / 'relocate.pt'}", "--action-horizon", "2"], "applies to DP, CP and DP-EDM only"),
                      ([ckpt, "--action-horizon", "99"], "--action-horizon 99: ")):
        r = run_cli(["--ckpt", *args, "--episodes", "1", "--max-steps", "2", "--no-progress"])
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "Dense" not in ln]
        assert r.returncode != 0 and len(lines) == 1 and why in lines[0], r.stderr


def test_runtime_openvino_gives_the_torch_episodes(ckpt_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("RNRDP_RUNTIME_CACHE", str(tmp_path / "cache"))
    ckpt = str(ckpt_dir / "relocate.pt")
    torch_r = evaluate_checkpoint(ckpt, "Relocate", episodes=2, seed=40, max_steps=25, progress=False)
    ov_r = evaluate_checkpoint(ckpt, "Relocate", episodes=2, seed=40, max_steps=25, progress=False, runtime="openvino")
    # float32 on other kernels: the same episodes up to rounding, not bit for bit
    assert ov_r.returns == pytest.approx(torch_r.returns, rel=1e-3) and ov_r.successes == torch_r.successes
    assert list((ckpt_dir / "relocate.pt.runtime").glob("*.onnx")) or list((tmp_path / "cache").glob("*.onnx"))


def test_stage_flags_of_a_maniskill3_task_are_counted(ckpt_dir, tmp_path):
    """StackCube-v1's own stages (info's yes/no entries) come back as the episodes that ever
    reached each; a cube at rest at the start counts as static in every episode."""
    out = tmp_path / "sc.json"
    r = run_cli(["eval", "--ckpt", str(ckpt_dir / "stackcube.pt"), "--env", "StackCube", "--episodes", "2",
                 "--max-steps", "8", "--no-progress", "--json", str(out)], timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    phases = json.loads(out.read_text())["phases"]
    assert {"is_cubeA_grasped", "is_cubeA_on_cubeB", "is_cubeA_static"} <= set(phases), phases
    assert "success" not in phases and all(0 <= n <= 2 for n in phases.values())
    assert phases["is_cubeA_static"] == 2
    assert f"is_cubeA_static {phases['is_cubeA_static']}" in r.stdout


def test_adroit_has_no_stage_flags(ckpt_dir):
    res = evaluate_checkpoint(str(ckpt_dir / "relocate.pt"), "Relocate", episodes=1, seed=40, max_steps=5, progress=False)
    assert res.phases == {} and "ever had" not in res.line()
