"""The automatic delay of DP async / rtc (rnrdp_server.execution.auto_delay), on given
(fake-clock) times: control steps counted as the RTC paper counts them."""

import pytest

from rnrdp_server.config import ModelsConfig, SpecError, parse_ckpt_spec, parse_sampler
from rnrdp_server.execution import auto_delay


@pytest.mark.parametrize("chunk,knob,latency,hz,want", [
    (38.6, 0, 0, 100, 4),     # 8 NFEs of 4.8 ms at 100 Hz: the chunk spans 4 control steps
    (40.0, 0, 0, 100, 4),     # exactly 4 periods is 4, not 5
    (12.0, 0, 0, 20, 1),      # faster than one period: still at least 1
    (10.0, 2.5, 10, 50, 2),   # 10 + 8 * 2.5 + 10 = 40 ms at 50 Hz: two periods
    (10.0, 2.5, 11, 50, 3),
])
def test_auto_delay_counts_control_steps(chunk, knob, latency, hz, want):
    d, why = auto_delay(chunk, 8, knob, latency, hz, dmax=7)
    assert d == want
    assert why.startswith("auto:") and f"{1000 / hz:.1f} ms period" in why and "capped" not in why


def test_auto_delay_past_the_chunk_is_capped_and_says_so():
    d, why = auto_delay(163.4, 8, 0, 0, 100, dmax=7)
    assert d == 7 and "wants 17, capped at 7" in why


def test_the_slack_adds_whole_steps_up_to_the_cap_and_says_so():
    assert auto_delay(12.0, 8, 0, 0, 20, dmax=7, slack=1) == (2, "auto: chunk 12.0 ms + 8 x 0 ms knob + 0 ms latency "
                                                               "= 12.0 ms over a 50.0 ms period, + 1 step of slack")
    d, why = auto_delay(38.6, 8, 0, 0, 100, dmax=7, slack=2)
    assert d == 6 and why.endswith("+ 2 steps of slack")
    d, why = auto_delay(60.0, 8, 0, 0, 100, dmax=7, slack=2)
    assert d == 7 and "+ 2 steps of slack wants 8, capped at 7" in why


def test_auto_lookahead_counts_whole_periods_up_to_the_buffers_last_slot():
    from rnrdp_server.execution import lookahead_delay

    assert lookahead_delay(4.0, 0, 0, 100, dmax=23)[0] == 0  # a reply inside the 10 ms period is on time
    d, why = lookahead_delay(4.0, 2.0, 25.0, 100, dmax=23)  # 31 ms: three whole periods late
    assert d == 3 and why.startswith("auto: relay step 4.0 ms + 2 ms knob + 25 ms latency = 31.0 ms") and "capped" not in why
    d, why = lookahead_delay(4.0, 0, 2000.0, 20, dmax=23)  # 2004 ms over 50 ms periods
    assert d == 23 and "wants 40, capped at the buffer's last slot 23" in why


def test_auto_dp_delay_counts_only_the_latency_beyond_the_shift(tmp_path):
    """100 ms of latency at the tiny DP's 20 Hz: d = 3 periods unshifted; with the plan shifted
    by 2 steps those two periods are covered, and d counts the chunk alone (1)."""
    from types import SimpleNamespace

    from rnrdp.checkpoint import load_policy
    from rnrdp_server.execution import ExecutionSettings, resolve_delays
    from rnrdp_server.testing import make_checkpoint

    path = make_checkpoint(tmp_path / "dp.pt", "dp", seed=1)
    got = {}
    for L in (0, 2):
        pol = load_policy(path, sampler="ddim", num_inference_steps=8, execution="async")
        m = SimpleNamespace(name="m", policy=pol, delay_source=None)
        resolve_delays([m], ExecutionSettings(expected_latency_ms=100.0, dp_latency_steps=L, delay_slack_steps=0))
        got[L] = (pol.delay_steps, pol.latency_steps, m.delay_source)
    assert got[0][:2] == (3, 0) and "+ 100 ms latency" in got[0][2]
    assert got[2][:2] == (1, 2) and "+ 0 ms latency" in got[2][2]


def _tiny_dp(tmp_path, execution="async"):
    from types import SimpleNamespace

    from rnrdp.checkpoint import load_policy
    from rnrdp_server.testing import make_checkpoint

    path = tmp_path / "dp.pt"
    if not path.exists():
        make_checkpoint(path, "dp", seed=1)
    pol = load_policy(path, sampler="ddim", num_inference_steps=8, execution=execution)
    return SimpleNamespace(name="m", policy=pol, delay_source=None, latency_source=None)


@pytest.mark.parametrize("latency,execution,want", [
    (0.0, "async", 0),
    (49.0, "async", 0),     # inside the tiny DP's 50 ms period: on time
    (100.0, "async", 2),    # two whole periods
    (149.0, "sync", 2),
    (2000.0, "sync", 7),    # capped where T_p=16, T_o=2, T_a=8 still holds the queue
    (2000.0, "async", 6),   # ... and async still has a switch one step ahead
])
def test_auto_latency_steps_are_the_whole_periods_of_the_expected_latency(tmp_path, latency, execution, want):
    from rnrdp_server.execution import ExecutionSettings, resolve_delays

    m = _tiny_dp(tmp_path, execution)
    resolve_delays([m], ExecutionSettings(expected_latency_ms=latency, dp_latency_steps=None))
    assert m.policy.latency_steps == want
    assert m.latency_source.startswith(f"auto: {latency:g} ms latency = {latency:.1f} ms over a 50.0 ms period")
    assert ("capped" in m.latency_source) == (latency == 2000.0)
    if execution == "async":  # the automatic d counts only what the shift leaves over
        assert m.policy.delay_steps >= 1 and f"+ {max(0.0, latency - 50.0 * want):g} ms latency" in m.delay_source


def test_auto_delay_times_the_chunk_at_the_expected_batch(tmp_path):
    """--expected-sessions N: the chunk is timed with N sessions in one batch, and says so."""
    from rnrdp_server.execution import ExecutionSettings, chunk_ms, resolve_delays

    m = _tiny_dp(tmp_path)
    resolve_delays([m], ExecutionSettings(expected_sessions=16))
    assert "auto: chunk at batch 16 " in m.delay_source and m.policy.delay_steps >= 1
    one, many = chunk_ms(m.policy, reps=2, batch=1), chunk_ms(m.policy, reps=2, batch=128)
    assert many > one  # 128 sessions' chunk is measurably longer than one session's, even for the tiny net


def test_the_flags_reach_the_served_metadata(tmp_path):
    """``--dp-latency-steps auto --expected-latency-ms 100 --expected-sessions 4`` as
    ``rnrdp-serve`` parses them: /models says L = 2 and how, and that d was timed at batch 4
    (at most --max-batch)."""
    from rnrdp_server.cli import build_parser, server_config
    from rnrdp_server.loading import load_served

    _tiny_dp(tmp_path)
    argv = ["--ckpt", f"{tmp_path / 'dp.pt'}:ddim8-async", "--dp-latency-steps", "auto", "--expected-latency-ms", "100",
            "--expected-sessions", "4", "--precision", "fp32", "--no-compile"]
    for extra, batch in (([], 4), (["--max-batch", "2"], 2)):
        (m,) = load_served(server_config(build_parser().parse_args(argv + extra)), "cpu")
        md = m.metadata()
        assert md["latency_steps"] == 2 and md["latency_source"].startswith("auto: 100 ms latency = 100.0 ms")
        assert f"auto: chunk at batch {batch} " in md["delay_source"] and "+ 0 ms latency" in md["delay_source"]


def test_auto_pipelined_lookahead_counts_the_pipelines_own_step_and_any_overrun():
    from rnrdp_server.execution import pipelined_lookahead_delay

    assert pipelined_lookahead_delay(4.0, 0, 0, 100, dmax=23)[0] == 1  # the step fits: one period late
    assert pipelined_lookahead_delay(4.0, 0, 25.0, 100, dmax=23)[0] == 3  # 10 + 25 ms
    d, why = pipelined_lookahead_delay(4.0, 18.0, 0, 100, dmax=23)  # the owed step overruns: 22 ms
    assert d == 2 and why.startswith("auto: max(period, relay step 4.0 ms + 18 ms knob) + 0 ms latency = 22.0 ms")


def test_specs_name_executions():
    assert parse_sampler("ddim8-rtc").suffix == "ddim8-rtc" and parse_sampler("DDPM-async").execution == "async"
    assert parse_sampler("ddim8").execution == "sync"
    spec = parse_ckpt_spec("fast=relocate.pt:pipelined")
    assert (spec.path, spec.name, spec.rnrdp_mode, spec.sampler) == ("relocate.pt", "fast", "pipelined", None)
    assert parse_ckpt_spec("relocate.pt:lookahead").rnrdp_mode == "lookahead"
    assert parse_ckpt_spec("relocate.pt:pipelined-lookahead").rnrdp_mode == "pipelined-lookahead"
    with pytest.raises(SpecError, match="unknown sampler 'ddim8-later'"):
        parse_sampler("ddim8-later")
    with pytest.raises(SpecError, match="--delay-steps expects an int >= 1 or auto, got 0"):
        ModelsConfig(["x.pt"], delay_steps=0)
    with pytest.raises(SpecError, match="--rnrdp-modes expects relay, pipelined, lookahead and/or pipelined-lookahead"):
        ModelsConfig(["x.pt"], rnrdp_modes="relay,rtc")
    with pytest.raises(SpecError, match="--rtc-beta expects a number > 0"):
        ModelsConfig(["x.pt"], rtc_beta=float("nan"))
