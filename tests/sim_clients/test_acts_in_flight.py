"""``rnrdp-client --realtime --acts-in-flight K``: each tick sends its observation while fewer
than K requests of the session are in flight (one connection each) and applies the newest
reply, so a round trip longer than the period costs each action its age, not the control
rate; through a real ``rnrdp-serve --acts-in-flight``, every act is answered in order.

The loop tests run on the real Relocate env (MuJoCo); they carry the ``sim`` tier by hand."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import ROOT, run_cli, start_server  # noqa: E402
from fakes import FakeClient  # noqa: E402

from rnrdp_sim.cli import EXIT_USAGE, main  # noqa: E402
from rnrdp_sim.runner import run_episode_realtime  # noqa: E402

SHIPPED = ROOT / "checkpoints" / "relocate-rnrdp"


def test_acts_in_flight_needs_realtime_and_a_count(capsys):
    assert main(["--env", "Relocate", "--acts-in-flight", "3"]) == EXIT_USAGE
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "--acts-in-flight 3 needs --realtime" in lines[0], lines
    assert main(["--env", "Relocate", "--realtime", "--acts-in-flight", "0"]) == EXIT_USAGE
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "--acts-in-flight must be in [1, 64]" in lines[0], lines


@pytest.mark.sim
def test_several_in_flight_deliver_a_reply_nearly_every_tick_each_as_old_as_the_latency(relocate):
    """An instant policy at 100 Hz with 35 ms added to every reply: one in flight gets a fresh
    action every 4th tick at best; five in flight (client + 4 companions on the same
    session) get one nearly every tick once the pipe is full, each 3-4 ticks old."""
    one = run_episode_realtime(relocate, FakeClient(relocate.action_dim), index=0, seed=0, session=0,
                               max_steps=60, rate_hz=100.0, added_latency_ms=35.0)
    lead, mates = FakeClient(relocate.action_dim), [FakeClient(relocate.action_dim) for _ in range(4)]
    five = run_episode_realtime(relocate, lead, index=0, seed=0, session=0, max_steps=60, rate_hz=100.0,
                                added_latency_ms=35.0, companions=mates)
    assert one.length == five.length == 60
    assert all(m.session_id == lead.session_id for m in mates)  # they act on the lead's session
    assert one.summary()["deadline_miss_rate"] >= 0.6
    assert five.summary()["deadline_miss_rate"] <= 0.25, five.summary()["deadline_miss_rate"]
    assert five.requests >= 50 and sum(c.calls for c in (lead, *mates)) == five.requests
    ages = [s.stale_ticks for s in five.steps[10:] if not s.held]
    assert ages and 2 <= sorted(ages)[len(ages) // 2] <= 4, ages  # the median reply is 3 ticks old


def _summary(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["runs"][0]["summary"]


@pytest.mark.sim
@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_acts_in_flight_through_a_real_server(tmp_path, transport):
    """The shipped Relocate RNR-DP served with --acts-in-flight 5, 40 ms added to every
    reply at 100 Hz: five in flight miss far fewer deadlines than one, and every act is
    answered (none refused as busy)."""
    srv = start_server({"relocate": SHIPPED}, zenoh=transport == "zenoh", extra=["--acts-in-flight", "5"])
    try:
        url = srv.zenoh if transport == "zenoh" else srv.http
        base = ["--env", "Relocate", "--server", url, "--realtime", "--episodes", "1", "--max-steps", "40",
                "--seed", "3", "--no-progress", "--no-plots", "--added-latency-ms", "40"]
        r1 = run_cli([*base, "--out", str(tmp_path / "k1")])
        r5 = run_cli([*base, "--acts-in-flight", "5", "--out", str(tmp_path / "k5")])
    finally:
        srv.stop()
    assert r1.returncode == 0, r1.stderr[-3000:]
    assert r5.returncode == 0, r5.stderr[-3000:]
    s1, s5 = _summary(tmp_path / "k1"), _summary(tmp_path / "k5")
    assert s1["steps"] == s5["steps"] == 40
    assert s1["deadline_miss_rate"] >= 0.6 and s5["deadline_miss_rate"] <= 0.5 * s1["deadline_miss_rate"], (s1, s5)
    assert s5["requests"] >= 2 * s1["requests"]
    rep = json.loads((tmp_path / "k5" / "report.json").read_text())
    assert rep["settings"]["acts_in_flight"] == 5
