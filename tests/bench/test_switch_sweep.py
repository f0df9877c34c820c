"""bench/switch_sweep.py through its CLI: the shipped Relocate DP served async by a real
``rnrdp-serve`` per switch step, real-time episodes on the real simulator, cut short.  Each
point's server must run at the ``d`` the sweep gave it, and ``--plot`` must redraw the PNG
from the JSON alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ROOT / "bench" / "switch_sweep.py"


def run(tmp_path: Path, *args: str, timeout: float = 150) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SWEEP), *args], cwd=tmp_path, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_each_point_runs_at_its_switch_step_and_replots_from_json(tmp_path, png_size):
    out, js, png, again = tmp_path / "runs", tmp_path / "d.json", tmp_path / "d.png", tmp_path / "again.png"
    r = run(tmp_path, "--env", "Relocate", "--models", f"a={ROOT}/checkpoints/relocate-dp:ddim8-async",
            "--steps", "1,3", "--episodes", "1", "--sessions", "1", "--max-steps", "12",
            "--serve-arg=--precision=fp32", "--out", str(out), "--json", str(js), "--png", str(png))
    assert r.returncode == 0, r.stderr[-3000:]
    for d in (1, 3):
        model = json.loads((out / f"a-d{d}" / "report.json").read_text())["model"]
        assert (model["execution"], model["delay_steps"], model["delay_source"]) == ("async", d, "given (--delay-steps)")
    flat = json.loads(js.read_text())
    assert {k.rsplit(".", 1)[0] for k in flat} == {"a.d1", "a.d3"} and 0.0 <= flat["a.d3.deadline_miss_rate"] <= 1.0
    assert png_size(png)[0] > 600
    r = run(tmp_path, "--plot", str(js), "--png", str(again))
    assert r.returncode == 0 and png_size(again) == png_size(png) and "a             3" in r.stdout, r.stdout + r.stderr


def test_bad_steps_are_one_line(tmp_path):
    for args, want in ((["--models", "a=x.pt:ddim8-async", "--steps", "0,1"], "--steps expects distinct ints >= 1"),
                       (["--steps", "1"], "--models is required"),
                       (["--plot", "nope.json", "--png", "x.png"], "--plot nope.json:")):
        r = run(tmp_path, *args, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and want in lines[0], (args, r.stderr)
