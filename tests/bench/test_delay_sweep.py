"""bench/delay_sweep.py end to end, through its CLI: the shipped Relocate checkpoints served
by a real ``rnrdp-serve``, real-time episodes on the real simulator, cut short.  The delay
must show up where it was put: in every round trip on the latency axis, in the forwards on
the forward axis."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ROOT / "bench" / "delay_sweep.py"
FIGURES = ("success_rate", "success_ci95_lo", "success_ci95_hi", "deadline_miss_rate", "latency_p50_ms",
           "latency_p99_ms", "delay_steps", "latency_p50_steps", "episodes")


def sweep(tmp_path: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SWEEP), "--no-progress", *args], cwd=tmp_path, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_latency_axis_two_models_json_and_png(tmp_path, png_size):
    out, png = tmp_path / "sweep.json", tmp_path / "sweep.png"
    r = sweep(tmp_path, "--delays", "0,30", "--episodes", "1", "--sessions", "1", "--max-steps", "30",
              "--json", str(out), "--png", str(png))
    assert r.returncode == 0, r.stderr[-3000:]
    flat = json.loads(out.read_text())
    want = {f"{m}.{d}ms.{k}" for m in ("rnrdp", "ddim8") for d in ("0", "30") for k in FIGURES}
    assert set(flat) == want, sorted(set(flat) ^ want)
    for m in ("rnrdp", "ddim8"):
        # every reply is held back 30 ms, so even the median round trip is
        assert flat[f"{m}.30ms.latency_p50_ms"] >= 30.0
        assert flat[f"{m}.30ms.latency_p50_steps"] >= 3 and flat[f"{m}.30ms.delay_steps"] == 3  # 100 Hz: 10 ms
        assert flat[f"{m}.0ms.delay_steps"] == 0 and flat[f"{m}.0ms.episodes"] == 1
        assert flat[f"{m}.30ms.deadline_miss_rate"] >= 0.6  # a fresh action at most every 4th tick
        sr, lo, hi = (flat[f"{m}.0ms.{k}"] for k in ("success_rate", "success_ci95_lo", "success_ci95_hi"))
        assert 0.0 <= lo <= sr <= hi <= 1.0 and hi - lo > 0.5  # one episode: a wide Wilson interval
    rows = [ln.split() for ln in r.stdout.splitlines() if ln.split()[:1] in (["rnrdp"], ["ddim8"])]
    assert [(row[0], row[1], row[2]) for row in rows] == [
        ("rnrdp", "0", "0"), ("rnrdp", "30", "3"), ("ddim8", "0", "0"), ("ddim8", "30", "3")]
    w, h = png_size(png)
    assert w > 600 and h > 300 and png.stat().st_size > 20_000


def test_forward_axis_slows_every_served_forward(tmp_path):
    """One server per delay, each with --forward-delay-ms D (and the extra --serve-arg):
    RNR-DP runs a forward for every act, so every round trip at D is D long or more (a
    lower bound: the 2-core machine's load moves the rest by tens of ms between runs)."""
    out, runs = tmp_path / "fwd.json", tmp_path / "runs"
    r = sweep(tmp_path, "--axis", "forward", "--models", f"rnrdp={ROOT}/checkpoints/relocate-rnrdp",
              "--delays", "0,25", "--episodes", "1", "--sessions", "1", "--max-steps", "20",
              "--serve-arg=--precision=fp32", "--json", str(out), "--out", str(runs))
    assert r.returncode == 0, r.stderr[-3000:]
    flat = json.loads(out.read_text())
    assert flat["rnrdp.25ms.latency_p50_ms"] >= 25.0
    assert flat["rnrdp.25ms.delay_steps"] == 3  # ceil(25 / 10)
    rep = json.loads((runs / "rnrdp-25ms" / "report.json").read_text())
    assert rep["added_latency_ms"] == 0  # this axis adds nothing at the client
    tl = rep["runs"][0]["timeline"]
    rtts = [v for v, w in zip(tl["rtt_ms"], tl["warmup"]) if v is not None and not w]
    assert rtts and min(rtts) >= 25.0, rtts
    assert (runs / "rnrdp-0ms" / "report.json").is_file()  # --out keeps every run's report


def test_a_server_that_will_not_start_is_one_line(tmp_path):
    r = sweep(tmp_path, "--serve-args", "--no-such-flag 1", "--delays", "0", "--episodes", "1", timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and len(lines) == 1, r.stderr[-2000:]
    assert lines[0].startswith("delay_sweep: rnrdp-serve --no-such-flag 1 did not start") and "--no-such-flag" in lines[0]


def test_bad_options_are_one_line_with_exit_2(tmp_path):
    for args, want in ((["--delays", "0,-10"], "got '-10'"), (["--models", "rnrdp"], "got 'rnrdp'"),
                       (["--axis", "forward", "--tell-server"], "--tell-server goes with --axis latency"),
                       (["--episodes", "0"], "--episodes must be >= 1, got 0")):
        r = sweep(tmp_path, *args, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and want in lines[0], (args, r.stderr)


def test_tell_server_gives_each_delay_its_own_server_and_latency(tmp_path):
    """--tell-server: the server of delay D gets --expected-latency-ms D, which an async DP
    model counts into its automatic delay steps (20 ms at 100 Hz: 2 steps more than at 0)."""
    out = tmp_path / "runs"
    r = sweep(tmp_path, "--models", f"a={ROOT}/checkpoints/relocate-dp:ddim8-async", "--delays", "0,20",
              "--tell-server", "--episodes", "1", "--sessions", "1", "--max-steps", "10",
              "--serve-arg=--precision=fp32", "--serve-arg=--delay-slack-steps=0", "--out", str(out),
              "--json", str(tmp_path / "t.json"))
    assert r.returncode == 0, r.stderr[-3000:]
    steps = {d: json.loads((out / f"a-{d}ms" / "report.json").read_text())["model"]["delay_steps"] for d in (0, 20)}
    assert steps[20] > steps[0] >= 1, steps
    # each delay's server says how it chose d, in the sweep's own output
    said = [ln for ln in r.stdout.splitlines() if ln.startswith("# a: ")]
    assert len(said) == 2, r.stdout
    for d, line in zip((0, 20), said):
        assert line.startswith(f"# a: execution async; d = {steps[d]} (auto: ") and line.endswith(f"(at {d} ms)"), line
    assert json.loads((tmp_path / "t.json").read_text())["a.20ms.latency_p50_ms"] >= 20.0
