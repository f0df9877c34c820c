"""``rnrdp-client --realtime --added-latency-ms D``: every reply reaches the control loop D ms
after it arrived, and the round trips recorded include it; 0 adds nothing; bad values stop
the client in one line.

The loop tests run on the real Relocate env (MuJoCo) and the served one through a real
``rnrdp-serve``; they carry the ``sim`` tier by hand, as their neighbours that drive a
simulator get it from the conftest's table.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import ROOT, run_cli, start_server  # noqa: E402
from fakes import FakeClient  # noqa: E402

from rnrdp_sim.cli import EXIT_USAGE, main  # noqa: E402
from rnrdp_sim.runner import run_episode_realtime  # noqa: E402

SHIPPED = ROOT / "checkpoints" / "relocate-rnrdp"


@pytest.mark.parametrize("value", ["-5", "nan", "inf", "-0.001"])
def test_bad_added_latency_is_one_line_naming_it(value, capsys):
    assert main(["run", "--env", "Relocate", "--realtime", f"--added-latency-ms={value}"]) == EXIT_USAGE
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rnrdp-client: --added-latency-ms must be in [0, "), lines
    assert f"(got {value})" in lines[0]


def test_added_latency_needs_realtime(capsys):
    assert main(["--env", "Relocate", "--added-latency-ms", "20"]) == EXIT_USAGE
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "--added-latency-ms 20 needs --realtime" in lines[0], lines


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_the_loop_refuses_a_bad_added_latency(value):
    with pytest.raises(ValueError, match=f"got {value!r}"):
        run_episode_realtime(None, None, index=0, seed=0, session=0, max_steps=1, rate_hz=100.0,
                             added_latency_ms=value)


@pytest.mark.sim
def test_the_loop_sees_every_reply_d_ms_late(relocate):
    """An instant policy at 100 Hz: with 35 ms added, a fresh action lands at most every 4th
    tick and every round trip is >= 35 ms; with 0, nearly every tick is fresh."""
    fast = run_episode_realtime(relocate, FakeClient(relocate.action_dim), index=0, seed=0, session=0,
                                max_steps=40, rate_hz=100.0)
    c = FakeClient(relocate.action_dim)
    slow = run_episode_realtime(relocate, c, index=0, seed=0, session=0, max_steps=40, rate_hz=100.0,
                                added_latency_ms=35.0)
    assert fast.length == slow.length == 40
    assert max(fast.rtts) < 35.0 and fast.misses <= 8  # (a busy 2-core machine may lose a few ticks)
    assert slow.rtts and min(slow.rtts) >= 35.0
    # one reply in flight, and each fresh >= 3 ticks after the last (4 on time, below)
    assert slow.requests == c.calls <= 1 + math.ceil(40 / 3)
    fresh = [s.t for s in slow.steps if not s.held]
    # 35 ms late: 4 ticks of 10 ms apart (3 where a tick ran late, on a busy machine)
    assert all(b - a >= 3 for a, b in zip(fresh, fresh[1:])), fresh
    assert slow.summary()["deadline_miss_rate"] >= 0.7


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


@pytest.mark.sim
def test_added_latency_through_a_real_server(tmp_path):
    """The shipped Relocate RNR-DP, served: the same seed at D = 0 and D = 40 ms; the
    reports carry D, and every round trip at 40 is >= 40 ms."""
    srv = start_server({"relocate": SHIPPED})
    try:
        base = ["--env", "Relocate", "--server", srv.http, "--realtime", "--episodes", "1", "--max-steps", "30",
                "--seed", "3", "--no-progress", "--no-plots"]
        r0 = run_cli([*base, "--out", str(tmp_path / "d0")])
        r40 = run_cli([*base, "--added-latency-ms", "40", "--out", str(tmp_path / "d40")])
    finally:
        srv.stop()
    assert r0.returncode == 0, r0.stderr[-3000:]
    assert r40.returncode == 0, r40.stderr[-3000:]
    rep0, rep40 = _report(tmp_path / "d0"), _report(tmp_path / "d40")
    for rep, d in ((rep0, 0.0), (rep40, 40.0)):
        assert rep["added_latency_ms"] == rep["settings"]["added_latency_ms"] == d
        run = rep["runs"][0]
        assert run["added_latency_ms"] == run["summary"]["added_latency_ms"] == d
        assert [e["added_latency_ms"] for e in run["episodes"]] == [d]
    s0, s40 = rep0["runs"][0]["summary"], rep40["runs"][0]["summary"]
    rtts = [v for v, w in zip(rep40["runs"][0]["timeline"]["rtt_ms"], rep40["runs"][0]["timeline"]["warmup"])
            if v is not None and not w]
    assert rtts and min(rtts) >= 40.0
    assert s40["latency_ms"]["p50"] >= 40.0 and np.isfinite(s40["latency_ms"]["p99"])
    # one reply in flight, each >= 4 ticks of 10 ms after the last (3 where a tick ran late)
    assert s40["requests"] <= 1 + math.ceil(30 / 3) and s40["deadline_miss_rate"] >= 0.6
    # (what D = 0 leaves unchanged is pinned by the loop test above: served round trips at
    # D = 0 move by tens of ms with this 2-core machine's load)
    assert s0["steps"] == s40["steps"] == 30
