"""bench/stackcube_failures.py: stage counts and releases on the way, from records and from a real run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from stackcube_failures import summarise  # noqa: E402


def _rec(grasped, on_b, success, releases=0, cmds=(), end=(0.1, 0.0, 0.0)):
    return dict(grasped=grasped, on_b=on_b, success=success, releases=releases, held=False,
                carry_cmds=list(cmds), end=list(end))


def test_summary_counts_each_stage_and_tells_a_release_from_a_slip():
    recs = [
        _rec(True, True, True, cmds=(-1.0, -1.0, 1.0)),           # stacked: the release over B
        _rec(True, False, False, releases=1, cmds=(-1.0, 0.9)),   # opened on the way
        _rec(True, False, False, releases=1, cmds=(-1.0, -0.98), end=(0.0, 0.2, 0.0)),  # slipped
        _rec(True, True, False),                                   # on B, never at rest
        _rec(False, False, False),
    ]
    s = summarise(recs)
    assert (s["episodes"], s["grasped"], s["on_b"], s["success"]) == (5, 4, 2, 1)
    assert (s["grasped_never_on_b"], s["released_before_b"], s["released_before_b_with_open_cmd"]) == (2, 2, 1)
    assert s["on_b_not_success"] == 1
    assert s["end_xy_mm_never_on_b_median"] == pytest.approx(150.0)
    assert s["carry_steps"] == 7 and s["carry_open_cmd_frac"] == pytest.approx(2 / 7)


def test_a_real_stackcube_run_prints_a_consistent_summary(tmp_path):
    out = tmp_path / "f.json"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "stackcube_failures.py"), "--ckpt",
                        str(ROOT / "checkpoints" / "stackcube-rnrdp"), "--episodes", "2", "--max-steps", "60",
                        "--json", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["episodes"] == 2 and 0 <= s["success"] <= s["on_b"] <= s["grasped"] <= 2
    assert s["grasped"] == 2  # the shipped policy reaches its grasp by step 60 on these seeds
    eps = json.loads(out.read_text())["episodes"]
    assert len(eps) == 2 and all(len(e["end"]) == 3 for e in eps)
    assert s["carry_steps"] == sum(len(e["carry_cmds"]) for e in eps) > 0


def test_a_checkpoint_of_another_task_is_refused():
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "stackcube_failures.py"), "--ckpt",
                        str(ROOT / "checkpoints" / "relocate-rnrdp"), "--episodes", "1"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "not StackCube-v1" in r.stderr
