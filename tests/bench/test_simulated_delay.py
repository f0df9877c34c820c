"""bench/simulated_delay.py in the real Relocate simulator: an RNR-DP act sees the observation
of d steps before; the async policies get d as their delay; a synchronous chunk's plans are
held; the command prints a cell per model and delay and writes its JSON and plot."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint
from rnrdp_server.testing import make_checkpoint


class StillPolicy:
    """Always the zero action, recording what it was shown: the trajectory is then the same
    whatever the delay, so the observations shown can be compared step by step."""

    def __init__(self):
        self.shown: list[np.ndarray] = []

    def new_state(self, seeds):
        return len(seeds)

    def act(self, n, obs):
        self.shown.append(obs.numpy().copy())
        return torch.zeros(n, 30), torch.ones(n, dtype=torch.long)


def test_an_act_sees_the_observation_of_d_steps_before(bench_script):
    from rnrdp_sim.envs import make_env, resolve_env

    bench = bench_script("simulated_delay")
    spec = resolve_env("Relocate", max_episode_steps=12)
    make = make_env
    now, late = StillPolicy(), StillPolicy()
    bench.run_stale(now, spec, make, [0, 1], 0)
    bench.run_stale(late, spec, make, [0, 1], 3)
    assert len(now.shown) == len(late.shown) == 12
    for k in range(12):
        np.testing.assert_array_equal(late.shown[k], now.shown[max(0, k - 3)])
    assert not np.array_equal(now.shown[5], now.shown[2])  # the observations do change


def test_envs_reused_across_cells_give_what_fresh_ones_give(bench_script):
    from rnrdp_sim.envs import make_env, resolve_env

    bench = bench_script("simulated_delay")
    spec = resolve_env("Relocate", max_episode_steps=8)
    fresh, first, again = StillPolicy(), StillPolicy(), StillPolicy()
    bench.run_stale(fresh, spec, make_env, [4, 5], 1)
    pool = bench.EnvPool()
    try:
        envs = pool.get(spec, make_env, 2)
        bench.run_stale(first, spec, make_env, [7, 8], 0, envs)  # other seeds first: the envs have moved on
        assert pool.get(spec, make_env, 2) == envs  # the same envs, not new ones
        bench.run_stale(again, spec, make_env, [4, 5], 1, envs)
    finally:
        pool.close()
    for a, b in zip(fresh.shown, again.shown):
        np.testing.assert_array_equal(a, b)


def test_each_execution_gets_the_delay_its_own_way(tmp_path, bench_script):
    bench = bench_script("simulated_delay")
    dp = load_checkpoint(make_checkpoint(tmp_path / "dp.pt", "dp", obs_dim=39, action_dim=30))
    assert bench.how_served("rnrdp", None) == "stale"
    assert bench.how_served("dp", "ddim8") == "held" and bench.how_served("cp", None) == "held"
    assert bench.how_served("dp", "ddim8-async") == "async" and bench.how_served("dp", "ddim8-rtc") == "rtc"
    with pytest.raises(SystemExit, match="RNR-DP checkpoint takes no sampler"):
        bench.how_served("rnrdp", "ddim8")
    p = bench.cell_policy(dp, "ddim8-rtc", "rtc", 3)
    assert (p.mode, p.delay_steps) == ("rtc", 3)
    assert type(bench.cell_policy(dp, "ddim8-async", "async", 0)).__name__ == "DiffusionPolicy"  # d = 0: sync


def test_the_command_prints_every_cell_and_writes_json_and_a_plot(tmp_path, bench_script, capsys):
    bench = bench_script("simulated_delay")
    relay = make_checkpoint(tmp_path / "rnrdp.pt", "rnrdp", obs_dim=39, action_dim=30, buffer_size=8, task="Relocate")
    dp = make_checkpoint(tmp_path / "dp.pt", "dp", obs_dim=39, action_dim=30, task="Relocate")
    out_json, out_png = tmp_path / "d.json", tmp_path / "d.png"
    assert bench.main(["--env", "Relocate", "--episodes", "2", "--max-steps", "20", "--delays", "0,2",
                       "--models", f"relay={relay},sync={dp}:ddim2,async={dp}:ddim2-async",
                       "--json", str(out_json), "--png", str(out_png)]) == 0
    said = capsys.readouterr().out
    for name, how in (("relay", "stale"), ("sync", "held"), ("async", "async")):
        assert any(line.split()[:2] == [name, how] and line.count("%") == 2 for line in said.splitlines()), said
    rows = json.loads(out_json.read_text())["rows"]
    assert [(r["model"], r["delay_steps"]) for r in rows] == [(m, d) for m in ("relay", "sync", "async") for d in (0, 2)]
    assert all(r["episodes"] == 2 and 0 <= r["successes"] <= 2 for r in rows)
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --render prints the same lines again from the file, without running anything; --models picks and orders
    bench.main(["--render", str(out_json)])
    again = capsys.readouterr().out
    assert [ln for ln in again.splitlines() if ln.split()[:1] in (["relay"], ["sync"], ["async"])] == \
        [ln for ln in said.splitlines() if ln.split()[:1] in (["relay"], ["sync"], ["async"])]
    bench.main(["--render", str(out_json), "--models", "async,relay"])
    assert [ln.split()[0] for ln in capsys.readouterr().out.splitlines()[2:]] == ["async", "relay"]
    with pytest.raises(SystemExit, match="no model rtc in"):
        bench.main(["--render", str(out_json), "--models", "rtc"])


def test_a_plot_of_cells_at_0_and_100_percent(tmp_path, bench_script):
    bench = bench_script("simulated_delay")
    from rnrdp_sim.metrics import wilson_interval

    rows = [{"model": "m", "delay_steps": d, "success_rate": k / 100, "ci95": list(wilson_interval(k, 100))}
            for d, k in ((0, 100), (1, 0))]
    bench.plot(rows, tmp_path / "p.png", "t")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_a_delay_past_the_chunks_room_has_no_async_cell(tmp_path, bench_script, capsys):
    bench = bench_script("simulated_delay")
    dp = make_checkpoint(tmp_path / "dp.pt", "dp", obs_dim=39, action_dim=30, task="Relocate", action_horizon=2)
    assert bench.main(["--env", "Relocate", "--episodes", "1", "--max-steps", "6", "--delays", "2,3",
                       "--models", f"async={dp}:ddim2-async"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("async"))
    assert line.count("%") == 1 and line.endswith("d > its max"), line  # T_a = 2: d = 2 runs, d = 3 does not
