"""Pieces of the sim clients that need no server: env resolution, metrics, loops, reports, plots."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from fakes import FakeClient, ResetlessClient  # noqa: E402

from rnrdp_sim.check import ModelMismatch, choose_model, env_problems  # noqa: E402
from rnrdp_sim.envs import EnvUnavailable, check_available, make_env, phase_flags, resolve_env  # noqa: E402
from rnrdp_sim.metrics import latency_stats, wilson_interval  # noqa: E402
from rnrdp_sim.plots import plot_success_bars  # noqa: E402
from rnrdp_sim.report import (  # noqa: E402
    RateRun, build_report, column_names, compare, load_reports, summary_entries, write_outputs,
)
from rnrdp_sim.runner import RunSpec, run_episode_realtime, run_episode_sync, run_episodes  # noqa: E402

PNG_SIG = b"\x89PNG\r\n\x1a\n"


def test_resolve_names_and_paper_lengths():
    r = resolve_env("Relocate")
    assert (r.env_id, r.family, r.max_episode_steps, r.control_hz) == ("AdroitHandRelocate-v1", "adroit", 400, 100.0)
    assert resolve_env("hammer").max_episode_steps == 400
    assert resolve_env("Door").max_episode_steps == 300
    assert resolve_env("Pen").max_episode_steps == 200
    assert resolve_env("AdroitHandDoor-v1").name == "Door"
    sc = resolve_env("StackCube")
    assert (sc.env_id, sc.family, sc.control_mode) == ("StackCube-v1", "maniskill3", "pd_ee_delta_pos")
    assert resolve_env("StackCube-v0").family == "maniskill2"
    assert resolve_env("TurnFaucet").family == "maniskill2"
    assert resolve_env("PushChair").env_id == "PushChair-v1" and resolve_env("PushChair").family == "maniskill2"
    assert resolve_env("PushT").control_mode == "pd_ee_delta_pose"
    other = resolve_env("LiftPegUpright-v1")
    assert other.family == "maniskill3" and other.control_mode is None
    assert resolve_env("Relocate", max_episode_steps=7).max_episode_steps == 7
    with pytest.raises(EnvUnavailable, match="unknown environment"):
        resolve_env("NoSuchTask")


def test_maniskill2_missing_says_what_and_how():
    for name, asset in (("StackCube-v0", None), ("TurnFaucet", "partnet_mobility_faucet"), ("PushChair", "partnet_mobility_chair")):
        with pytest.raises(EnvUnavailable) as ei:
            check_available(resolve_env(name))
        msg = str(ei.value)
        assert "mani_skill2 is not installed" in msg and "sapien 2" in msg and "[maniskill2]" in msg
        if asset:
            assert asset in msg and "PartNet-Mobility" in msg


def test_adroit_env_real_dims_and_lengths():
    env = make_env(resolve_env("Relocate"))
    try:
        assert (env.obs_dim, env.action_dim, env.max_episode_steps) == (39, 30, 400)
        assert env.control_hz == pytest.approx(100.0)
        o = env.reset(3)
        assert o.dtype == np.float32 and o.shape == (39,)
        assert np.array_equal(o, env.reset(3))
    finally:
        env.close()


def test_phase_flags_keep_single_yes_no_entries():
    info = {"success": True, "grasped": np.array([True]), "on_b": np.bool_(False), "static": True,
            "elapsed_steps": np.array([3]), "dist": 0.2, "many": np.array([True, False])}
    assert phase_flags(info) == {"grasped": True, "on_b": False, "static": True}
    torch = pytest.importorskip("torch")
    assert phase_flags({"grasped": torch.tensor([True]), "n": torch.tensor([1])}) == {"grasped": True}


def test_wilson_and_stats():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    s = latency_stats([1.0, 2.0, 3.0, 100.0])
    assert s["max"] == 100.0 and s["p50"] == 2.5 and s["n"] == 4
    assert latency_stats([])["p50"] is None


def _meta(**kw):
    m = {"name": "m", "kind": "rnrdp", "env_id": "AdroitHandRelocate-v1", "control_mode": None, "obs_dim": 39, "action_dim": 30}
    m.update(kw)
    return m


def test_model_choice_and_mismatch():
    spec = resolve_env("Relocate")
    assert choose_model([_meta()], spec, None)["name"] == "m"
    with pytest.raises(ModelMismatch, match="env id"):
        choose_model([_meta(env_id="AdroitHandDoor-v1")], spec, None)
    with pytest.raises(ModelMismatch, match="no model 'x'"):
        choose_model([_meta()], spec, "x")
    both = [_meta(name="a"), _meta(name="b")]
    with pytest.raises(ModelMismatch, match="pick one with --model"):
        choose_model(both, spec, None)
    assert choose_model([_meta(name="a"), _meta(name="d", env_id="AdroitHandDoor-v1")], spec, None)["name"] == "a"
    sc = resolve_env("StackCube")
    with pytest.raises(ModelMismatch, match="control mode"):
        choose_model([_meta(env_id="StackCube-v1", control_mode="pd_joint_delta_pos", obs_dim=48, action_dim=4)], sc, None)

    class E:  # the live env's side
        spec = resolve_env("Relocate")
        control_mode = None
        obs_dim, action_dim = 39, 30

    assert env_problems(_meta(), E) == []
    probs = env_problems(_meta(obs_dim=40, action_dim=28), E)
    assert any("obs_dim" in p and "40" in p and "39" in p for p in probs)
    assert any("action_dim" in p and "28" in p and "30" in p for p in probs)


def test_sync_loop_records_every_step(relocate):
    c = FakeClient(relocate.action_dim)
    r = run_episode_sync(relocate, c, index=0, seed=1, session=0, max_steps=12, deadline_ms=10.0)
    assert r.length == 12 == len(r.steps) == c.calls == r.requests
    # Warm-up by reset(seed, first_obs) before the loop: every act is then judged.
    assert len(c.resets) == 1 and c.resets[0][0] == 1 and r.warmup_nfe == 7 and r.warmup_ms is not None
    assert np.array_equal(c.resets[0][1], c.obs_seen[0])
    assert not any(s.warmup for s in r.steps) and len(r.rtts) == 12
    assert r.misses == 0 and r.held == 0
    assert all(s.nfe == 1 for s in r.steps)


def test_sync_loop_without_reset_treats_first_act_as_warmup(relocate):
    c = ResetlessClient(relocate.action_dim)
    r = run_episode_sync(relocate, c, index=0, seed=1, session=0, max_steps=5, deadline_ms=10.0)
    assert r.steps[0].warmup and not any(s.warmup for s in r.steps[1:])
    assert len(r.rtts) == 4 and r.first_action_ms is not None and r.warmup_ms is None


def test_realtime_holds_last_action_when_late(relocate):
    # 100 Hz clock, every reply takes 25 ms: most ticks must repeat the previous action.
    c = FakeClient(relocate.action_dim, delay_s=0.025)
    applied = []
    orig = relocate.step
    relocate.step = lambda a: (applied.append(np.array(a)), orig(a))[1]
    try:
        r = run_episode_realtime(relocate, c, index=0, seed=0, session=0, max_steps=30, rate_hz=100.0)
    finally:
        relocate.step = orig
    assert r.length == 30
    s = r.summary()
    assert s["held_actions"] == s["deadline_misses"] > 15
    assert r.requests == c.calls < 15
    assert s["late_replies"] > 0
    # A held tick applies exactly the action of the tick before it.
    for i, st in enumerate(r.steps):
        if st.held:
            assert np.array_equal(applied[i], applied[i - 1])
            assert st.rtt_ms is None
    # Observations sent are always the newest: each request carries a different obs.
    assert len({o.tobytes() for o in c.obs_seen}) == len(c.obs_seen)


def test_realtime_fast_policy_meets_every_tick(relocate):
    c = FakeClient(relocate.action_dim, delay_s=0.0)
    r = run_episode_realtime(relocate, c, index=0, seed=0, session=0, max_steps=25, rate_hz=100.0)
    assert r.length == 25 and r.misses <= 6  # a busy shared 2-core machine may lose a few ticks
    assert r.requests == c.calls


def test_run_episodes_concurrent_deterministic_seeds():
    spec = RunSpec(episodes=5, seed=10, max_steps=4, sessions=3, deadline_ms=10.0)
    clients: dict[int, FakeClient] = {}

    def mk(session, seed):
        assert session not in clients  # at most one session per worker
        clients[session] = FakeClient(30, delay_s=0.005)
        return clients[session]

    out = run_episodes(lambda: make_env(resolve_env("Relocate")), mk, spec)
    assert [e.index for e in out] == list(range(5))
    assert [e.seed for e in out] == [10, 11, 12, 13, 14]
    # One session per worker that got an episode (a worker that starts after the others
    # drained the queue gets none), re-seeded for each of its episodes, closed at the end.
    assert 1 <= len(clients) <= 3 and set(clients) <= {0, 1, 2} and all(c.closed for c in clients.values())
    assert sorted(seed for c in clients.values() for seed, _ in c.resets) == [10, 11, 12, 13, 14]
    assert {e.session for e in out} == set(clients)
    for e in out:
        assert e.session_id == clients[e.session].session_id


def test_run_episodes_resetless_client_gets_one_session_per_episode():
    seeds = []

    def mk(session, seed):
        seeds.append(seed)
        return ResetlessClient(30)

    run_episodes(lambda: make_env(resolve_env("Relocate")), mk, RunSpec(episodes=3, seed=0, max_steps=3))
    assert seeds == [0, 1, 2]


def _fake_runs(relocate, n=3, steps=9):
    eps = []
    for i in range(n):
        eps.append(run_episode_sync(relocate, FakeClient(30), index=i, seed=i, session=0, max_steps=steps, deadline_ms=10.0))
    eps[1].success = True
    return [RateRun(rate_hz=100.0, deadline_ms=10.0, episodes=eps, wall_s=0.1)]


def test_report_plots_and_compare(tmp_path, relocate, capsys):
    runs = _fake_runs(relocate)
    env = relocate.describe()
    rep = build_report(env=env, model={"name": "fake", "kind": "rnrdp"}, server="http://127.0.0.1:1", mode="sync",
                       runs=runs, settings={})
    write_outputs(rep, runs, tmp_path)
    got = json.loads((tmp_path / "report.json").read_text())
    s = got["runs"][0]["summary"]
    assert s["episodes"] == 3 and s["successes"] == 1 and got["success_rate"] == pytest.approx(1 / 3)
    assert s["steps"] == 27 and s["judged_steps"] == 27 and s["latency_ms"]["n"] == 27
    lo, hi = got["success_ci95"]
    assert lo < 1 / 3 < hi
    assert got["plots"]["timeline"]["points"] == got["runs"][0]["episodes"][0]["length"] == 9
    for name in ("latency_timeline.png", "latency_cdf.png"):
        b = (tmp_path / name).read_bytes()
        assert b[:8] == PNG_SIG and len(b) > 5000
    assert got["steps_csv"]["rows"] == 27
    assert len((tmp_path / "steps.csv").read_text().splitlines()) == 28
    table = compare([tmp_path / "report.json", tmp_path])
    lines = table.splitlines()
    assert "latency p99 ms" in table and "success (95% CI)" in table and table.count("33% [") == 2  # percent, CI named
    assert lines[0].split()[0] == "fake" and "return (mean ± std)" in table
    mode = next(x for x in lines if x.startswith("mode"))
    assert mode.split()[1:] == ["lock-step", "lock-step"] and "sync" not in table
    assert column_names([("a", {"model": {"name": "m"}}), ("b", {"model": {"name": "m"}}), ("c", {"model": {"name": "k"}})]) == [
        "m (a)", "m (b)", "k"]  # headed by model, the folder added only where two share a name


def test_success_vs_rate_plot(tmp_path, relocate):
    runs = []
    for hz in (25.0, 50.0, 100.0):
        r = _fake_runs(relocate, n=2, steps=5)[0]
        runs.append(RateRun(rate_hz=hz, deadline_ms=1000 / hz, episodes=r.episodes, wall_s=0.1))
    rep = build_report(env=relocate.describe(), model={"name": "fake", "kind": "dp"}, server="zenoh", mode="realtime",
                       runs=runs, settings={})
    write_outputs(rep, runs, tmp_path)
    assert rep["transport"] == "zenoh"
    assert rep["plots"]["success_vs_rate"]["points"] == 3
    assert (tmp_path / "success_vs_rate.png").read_bytes()[:8] == PNG_SIG


def test_success_bars_from_reports(tmp_path, relocate):
    """Two runs' reports on disk -> one entry each (task, label, pooled rates) -> one PNG."""
    dirs = []
    for name, mode in (("fake-a", "sync"), ("fake-b", "realtime")):
        runs = _fake_runs(relocate, n=4 if name == "fake-a" else 2, steps=5)
        rep = build_report(env=relocate.describe(), model={"name": name, "kind": "rnrdp"}, server="http://127.0.0.1:1",
                           mode=mode, runs=runs, settings={})
        write_outputs(rep, runs, tmp_path / name, plots=False)
        dirs.append(tmp_path / name)
    entries = summary_entries(load_reports(dirs))
    assert [e["label"] for e in entries] == ["fake-a, lock-step", "fake-b, real-time"]
    assert {e["task"] for e in entries} == {"Relocate"}
    assert entries[0]["success_rate"] == pytest.approx(1 / 4) and entries[1]["success_rate"] == pytest.approx(1 / 2)
    lo, hi = entries[0]["success_ci95"]
    assert lo < 0.25 < hi
    assert [e["episodes"] for e in entries] == [4, 2] and all(e["deadline_ms"] == 10.0 for e in entries)
    assert all(0 < e["latency_p50"] <= e["latency_p99"] for e in entries)
    zero = {**entries[0], "task": "Door", "success_rate": 0.0, "success_ci95": [1e-17, 0.4]}
    out = plot_success_bars(entries + [zero], tmp_path / "bars.png", title="t")
    assert out["bars"] == 3 and out["tasks"] == ["Relocate", "Door"]
    assert out["panels"] == ["success", "deadline misses", "latency"] and out["axes"] == 2 * 3  # a latency panel per task
    with_latency = (tmp_path / "bars.png").read_bytes()
    assert with_latency[:8] == PNG_SIG
    # entries without latency (older callers): the two panels as before, a narrower image
    bare = [{k: e[k] for k in ("task", "label", "success_rate", "success_ci95", "deadline_miss_rate")} for e in entries]
    out2 = plot_success_bars(bare + [{**bare[0], "task": "Door", "success_rate": 0.0}], tmp_path / "bare.png", title="t")
    assert out2["panels"] == ["success", "deadline misses"] and out2["axes"] == 2 * 2
    assert png_width(tmp_path / "bare.png") < png_width(tmp_path / "bars.png")


def png_width(path) -> int:
    return int.from_bytes(Path(path).read_bytes()[16:20], "big")  # the IHDR chunk's width
