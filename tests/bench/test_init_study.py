"""bench/init_study.py: seed blocks summed per (task, init), Wilson intervals, the PNG."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _result(folder: Path, name: str, k: int, n: int) -> None:
    # the keys rnrdp-client eval --json writes that the table reads
    (folder / name).write_text(json.dumps({"successes": k, "episodes": n, "success_rate": k / n, "model": "m"}))


def test_blocks_are_summed_and_each_init_gets_its_column(tmp_path):
    _result(tmp_path, "door-rgb-ladder-s1000.json", 2, 50)
    _result(tmp_path, "door-rgb-ladder-s1050.json", 6, 50)
    _result(tmp_path, "door-rgb-ladder-matched-s1000.json", 2, 50)
    _result(tmp_path, "relocate-noise-s1000.json", 378, 400)
    (tmp_path / "notes.json").write_text("{}")  # not a result: ignored
    png = tmp_path / "out" / "laddering.png"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "init_study.py"), str(tmp_path), "--png", str(png)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:5]] for ln in r.stdout.splitlines()
            if ln.startswith("| ") and not ln.startswith("| task")}
    assert rows["door-rgb"] == ["8% [4, 15] (8/100)", "4% [1, 13] (2/50)", "-"]
    assert rows["relocate"] == ["-", "-", "94% [92, 96] (378/400)"]
    assert png.stat().st_size > 5000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_folder_without_results_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "init_study.py"), str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no TASK-INIT-sSEED.json results" in r.stderr and "Traceback" not in r.stderr
