"""End to end: a real ``rnrdp-serve`` subprocess, the real client library, real simulators.

Episodes are cut short with ``--max-steps`` so the whole file stays well under a minute
or two on 2 cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import ROOT, run_cli, sim_env, start_server  # noqa: E402
from rnrdp_server.testing import ServerProcess, free_port  # noqa: E402

PNG_SIG = b"\x89PNG\r\n\x1a\n"

# Runs rnrdp_sim's CLI with `import torch` made impossible: the Adroit path must not need it.
NO_TORCH = (
    "import sys; sys.modules['torch'] = None\n"
    "from rnrdp_sim.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "assert 'torch' not in sys.modules or sys.modules['torch'] is None, 'torch was imported'\n"
    "sys.exit(rc)\n"
)


def run_no_torch(args: list[str], timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, env=sim_env())


def load(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def check_png(path: Path, min_bytes: int = 5000) -> None:
    b = path.read_bytes()
    assert b[:8] == PNG_SIG, path
    assert len(b) > min_bytes, (path, len(b))


def check_consistent(rep: dict, *, episodes: int, steps: int, seed: int) -> None:
    """The report's numbers agree with the steps actually taken."""
    run = rep["runs"][0]
    s = run["summary"]
    eps = run["episodes"]
    assert s["episodes"] == len(eps) == episodes
    assert [e["seed"] for e in eps] == [seed + i for i in range(episodes)]
    assert all(e["length"] == steps for e in eps)  # Relocate never terminates early
    assert s["steps"] == episodes * steps == sum(e["length"] for e in eps)
    assert s["judged_steps"] == episodes * steps  # laddered by the warm-up reset: every act is judged
    assert s["requests"] == episodes * steps  # lock-step: one request per step
    assert s["latency_ms"]["n"] == episodes * steps
    assert all(e["warmup_nfe"] == rep["model"]["buffer_size"] - 1 for e in eps)  # laddering: f - 1 NFEs
    lat = s["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert 0.0 <= s["deadline_miss_rate"] <= 1.0
    assert s["deadline_misses"] == sum(e["deadline_misses"] for e in eps)
    assert s["successes"] == sum(e["success"] for e in eps)
    lo, hi = s["success_ci95"]
    assert 0.0 <= lo <= s["success_rate"] <= hi <= 1.0
    assert s["deadline_ms"] == pytest.approx(10.0)
    assert rep["env"]["env_id"] == "AdroitHandRelocate-v1"
    assert (rep["env"]["obs_dim"], rep["env"]["action_dim"], rep["env"]["control_hz"]) == (39, 30, pytest.approx(100.0))
    tl = run["timeline"]
    assert len(tl["rtt_ms"]) == steps
    assert rep["plots"]["timeline"]["points"] == steps == eps[0]["length"]
    assert rep["steps_csv"]["rows"] == episodes * steps
    for key in ("timeline", "cdf"):
        check_png(Path(rep["plots"][key]["path"]))


def test_relocate_http(server, tmp_path):
    out = tmp_path / "http"
    r = run_no_torch(["--env", "Relocate", "--server", server.http, "--model", "relocate", "--episodes", "2",
                      "--max-steps", "12", "--seed", "5", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = load(out)
    check_consistent(rep, episodes=2, steps=12, seed=5)
    assert rep["transport"] == "http" and rep["policy_kind"] == "rnrdp" and rep["mode"] == "sync"
    assert rep["model"]["name"] == "relocate"
    assert rep["nfe_per_action"] == pytest.approx(1.0)  # RNR-DP: one forward per action after warm-up
    assert "latency p99 ms" in r.stdout


def test_relocate_zenoh(server, tmp_path):
    out = tmp_path / "zenoh"
    r = run_no_torch(["--env", "Relocate", "--server", server.zenoh, "--model", "relocate", "--episodes", "1",
                      "--max-steps", "12", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = load(out)
    check_consistent(rep, episodes=1, steps=12, seed=0)
    assert rep["transport"] == "zenoh"


def test_deterministic_episodes(server, tmp_path):
    """Same --seed, same actions: per-episode seeds drive both env and policy noise."""
    rets = []
    for k in range(2):
        out = tmp_path / f"d{k}"
        r = run_cli(["--env", "Relocate", "--server", server.http, "--model", "relocate", "--episodes", "2",
                     "--max-steps", "8", "--seed", "11", "--out", str(out), "--no-plots", "--no-progress"])
        assert r.returncode == 0, r.stderr[-3000:]
        rets.append([e["return"] for e in load(out)["runs"][0]["episodes"]])
    assert rets[0] == rets[1]


def test_dp_nfe_and_compare(server, tmp_path):
    out = tmp_path / "dp"
    r = run_cli(["--env", "Relocate", "--server", server.http, "--model", "relocate_dp", "--episodes", "1",
                 "--max-steps", "17", "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"plot (timeline): {out / 'latency_timeline.png'}" in r.stdout and f"plot (cdf): {out / 'latency_cdf.png'}" in r.stdout
    rep = load(out)
    assert rep["policy_kind"] == "dp"
    tl = rep["runs"][0]["timeline"]
    nfe = tl["nfe"]
    # A chunk of T_a = 8 actions costs all its NFEs on the step that plans it, none on the others.
    planning = [t for t, n in enumerate(nfe) if n]
    assert planning == [0, 8, 16], nfe
    other = tmp_path / "rn"
    r2 = run_cli(["--env", "Relocate", "--server", server.http, "--model", "relocate", "--episodes", "1",
                  "--max-steps", "17", "--out", str(other), "--no-plots", "--no-progress"])
    assert r2.returncode == 0, r2.stderr[-3000:]
    png = tmp_path / "side_by_side.png"
    cmp_ = run_cli(["--compare", str(out / "report.json"), str(other), "--png", str(png)])
    assert cmp_.returncode == 0, cmp_.stderr
    assert "dp" in cmp_.stdout and "rnrdp" in cmp_.stdout and "deadline-miss rate" in cmp_.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"plot: {png}" in cmp_.stdout
    lonely = run_cli(["--png", str(tmp_path / "x.png")])
    assert lonely.returncode != 0 and "--png goes with --compare" in lonely.stderr


@pytest.mark.parametrize("env,model,obs,act", [("StackCube-v1", "stackcube", 48, 4), ("PushT-v1", "pusht", 31, 6)])
def test_maniskill3(server, tmp_path, env, model, obs, act):
    out = tmp_path / model
    r = run_cli(["--env", env, "--server", server.http, "--episodes", "1", "--max-steps", "6", "--out", str(out),
                 "--no-progress"], timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = load(out)
    assert rep["model"]["name"] == model  # picked by env when --model is left out
    assert rep["env"]["family"] == "maniskill3"
    assert (rep["env"]["obs_dim"], rep["env"]["action_dim"]) == (obs, act)
    assert rep["env"]["control_hz"] == pytest.approx(20.0)
    s = rep["runs"][0]["summary"]
    assert s["deadline_ms"] == pytest.approx(50.0)
    assert 1 <= s["steps"] <= 6 and s["requests"] == s["steps"]
    check_png(out / "latency_timeline.png")


def test_realtime_against_slowed_server(ckpt_dir, tmp_path):
    """Every forward takes 25 ms more: at 100 Hz most ticks hold the previous action; at 20 Hz few do."""
    srv = start_server({"relocate": ckpt_dir / "relocate.pt"}, extra=["--debug-forward-delay-ms", "25"])
    try:
        out = tmp_path / "rt"
        r = run_cli(["--env", "Relocate", "--server", srv.http, "--episodes", "1", "--max-steps", "30", "--realtime",
                     "--rate", "100", "20", "--out", str(out), "--no-progress"], timeout=180)
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        srv.stop()
    rep = load(out)
    assert rep["mode"] == "realtime"
    by_rate = {run["rate_hz"]: run for run in rep["runs"]}
    fast, slow = by_rate[100.0], by_rate[20.0]
    s = fast["summary"]
    assert s["steps"] == 30
    assert s["held_actions"] == s["deadline_misses"] > 10
    assert s["requests"] < 30  # the world did not wait for the policy
    assert s["latency_ms"]["p50"] > 25.0
    ep = fast["episodes"][0]
    assert ep["held_actions"] == sum(fast["timeline"]["held"])
    assert slow["summary"]["deadline_miss_rate"] < s["deadline_miss_rate"]
    check_png(out / "success_vs_rate.png")
    assert rep["plots"]["success_vs_rate"]["points"] == 2
    assert rep["plots"]["timeline"]["held"] == ep["held_actions"]


def test_api_key_over_http_and_zenoh_and_kept_out_of_the_report(ckpt_dir, tmp_path):
    """Against a keyed server: --api-key (or RNRDP_API_KEY) runs the episodes on both
    transports; without it the client stops with one line; the key is in no output file."""
    key = "sim-4c1f9e07b2a6d8"
    keys = tmp_path / "keys"
    keys.write_text(f"robot:{key}\n")
    keys.chmod(0o600)
    zep = f"tcp/127.0.0.1:{free_port()}"  # (start_server's Zenoh readiness probe has no key)
    srv = ServerProcess(["--ckpt", f"relocate={ckpt_dir / 'relocate.pt'}", "--http", "127.0.0.1:0", "--zenoh",
                         "--zenoh-listen", zep, "--api-keys", str(keys)], env=sim_env()).start()
    try:
        base = ["--env", "Relocate", "--episodes", "1", "--max-steps", "4", "--no-progress", "--no-plots"]
        r = run_cli([*base, "--server", srv.http, "--out", str(tmp_path / "nokey")])
        assert r.returncode != 0 and "refused this client's API key" in r.stderr and "Traceback" not in r.stderr
        r = run_cli([*base, "--server", srv.http, "--api-key", key, "--out", str(tmp_path / "http")])
        assert r.returncode == 0, r.stderr[-3000:]
        r = run_cli([*base, "--server", f"zenoh:{zep}", "--out", str(tmp_path / "zenoh")],
                    env={**sim_env(), "RNRDP_API_KEY": key})
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        srv.stop()
    for run in ("http", "zenoh"):
        assert load(tmp_path / run)["runs"][0]["summary"]["steps"] == 4
        for f in (tmp_path / run).iterdir():
            assert key not in f.read_text(errors="replace"), f
    assert "--api-key" in load(tmp_path / "http")["argv"] and "***" in load(tmp_path / "http")["argv"]


def test_mismatch_refused(server, tmp_path):
    r = run_cli(["--env", "Relocate", "--server", server.http, "--model", "door", "--episodes", "1",
                 "--out", str(tmp_path / "x")])
    assert r.returncode == 4, (r.returncode, r.stderr)
    assert "AdroitHandDoor-v1" in r.stderr and "AdroitHandRelocate-v1" in r.stderr and "env id" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    # The other way round: a Relocate model asked to drive Door.
    r = run_cli(["--env", "Door", "--server", server.http, "--model", "relocate", "--episodes", "1"])
    assert r.returncode == 4 and "AdroitHandRelocate-v1" in r.stderr


def test_dims_mismatch_refused(ckpt_dir, tmp_path):
    subprocess.run([sys.executable, str(Path(__file__).parent / "make_ckpts.py"), str(tmp_path), "bad=Relocate:rnrdp:40:28"],
                   check=True, capture_output=True, cwd=ROOT, timeout=120)
    srv = start_server({"bad": tmp_path / "bad.pt"})
    try:
        r = run_cli(["--env", "Relocate", "--server", srv.http, "--episodes", "1"])
    finally:
        srv.stop()
    assert r.returncode == 4, r.stderr
    assert "obs_dim" in r.stderr and "40" in r.stderr and "39" in r.stderr
    assert "action_dim" in r.stderr and "28" in r.stderr and "30" in r.stderr
    assert "Traceback" not in r.stderr


def test_maniskill2_missing_is_explained(server, tmp_path):
    """With no ManiSkill2 venv to re-run in (RNRDP_MS2_VENV names none), one line says how to make it."""
    env = dict(sim_env(), RNRDP_MS2_VENV=str(tmp_path / "no-venv"))
    for name in ("TurnFaucet", "StackCube-v0", "PushChair-v1"):
        r = run_cli(["--env", name, "--server", server.http, "--episodes", "1"], env=env)
        assert r.returncode == 3, r.stderr
        assert "mani_skill2 is not installed" in r.stderr and "bash scripts/setup-ms2.sh" in r.stderr, r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr


def test_missing_vulkan_is_explained(server):
    env = dict(sim_env(), VK_ICD_FILENAMES="/nonexistent/none.json")
    r = run_cli(["--env", "PushT", "--server", server.http, "--episodes", "1"], env=env, timeout=120)
    assert r.returncode == 3, r.stderr[-3000:]
    assert "Vulkan" in r.stderr and "lavapipe" in r.stderr and "mesa-vulkan-drivers" in r.stderr
    assert "Traceback" not in r.stderr


def test_server_unreachable_is_explained(tmp_path):
    from conftest import free_port

    r = run_cli(["--env", "Relocate", "--server", f"http://127.0.0.1:{free_port()}", "--episodes", "1",
                 "--timeout", "2"])
    assert r.returncode == 5, r.stderr
    assert "cannot use the policy server" in r.stderr and "Traceback" not in r.stderr


def test_four_concurrent_sessions(server, tmp_path):
    out = tmp_path / "s4"
    r = run_cli(["--env", "Relocate", "--server", server.http, "--model", "relocate", "--episodes", "4",
                 "--sessions", "4", "--max-steps", "10", "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = load(out)
    run = rep["runs"][0]
    eps = run["episodes"]
    assert [e["seed"] for e in eps] == [0, 1, 2, 3]
    assert len({e["session"] for e in eps}) == 4
    ids = [e["session_id"] for e in eps]
    assert all(isinstance(i, str) and i for i in ids) and len(set(ids)) == 4, ids  # one server session each
    per = run["summary"]["per_session_latency_ms"]
    assert len(per) == 4 and all(v["n"] == 10 for v in per.values())
    assert run["summary"]["steps"] == 40
    # concurrent: the server put acts of different sessions into one forward (a lone
    # session's batch is 1; the four ladder together at the start, f forwards each)
    assert run["summary"]["batch_max"] >= 2, run["summary"]


def test_list_models_over_zenoh(server):
    r = run_cli(["--list-models", "--server", server.zenoh])
    assert r.returncode == 0, r.stderr
    rows = {line.split()[0]: line.split() for line in r.stdout.splitlines()[2:]}  # a table: header, rule, rows
    assert set(rows) == {"relocate", "relocate_dp", "door", "stackcube", "pusht"}, r.stdout
    assert rows["relocate"][1:3] == ["rnrdp", "AdroitHandRelocate-v1"] and rows["relocate_dp"][1] == "dp"
