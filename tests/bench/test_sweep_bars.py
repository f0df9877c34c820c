"""bench/sweep_bars.py through its CLI, on sweep JSON files in delay_sweep's flat format:
blocks pool by model, the interval is Wilson's on the pooled counts, and bad groups are
one line with exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rnrdp_sim.metrics import wilson_interval

ROOT = Path(__file__).resolve().parents[2]
BARS = ROOT / "bench" / "sweep_bars.py"


def block(path: Path, delay: int, cells: dict[str, tuple[float, int, float]]) -> Path:
    """A delay_sweep --json file: ``{model: (success_rate, episodes, deadline_miss_rate)}``."""
    flat = {}
    for m, (rate, n, miss) in cells.items():
        flat.update({f"{m}.{delay}ms.success_rate": rate, f"{m}.{delay}ms.episodes": n,
                     f"{m}.{delay}ms.deadline_miss_rate": miss, f"{m}.{delay}ms.latency_p50_ms": 101.0})
    path.write_text(json.dumps(flat))
    return path


def bars(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BARS), *args], cwd=tmp_path, capture_output=True, text=True, timeout=120)


def test_blocks_pool_by_model_with_wilson_intervals_and_a_png(tmp_path, png_size):
    a = block(tmp_path / "a.json", 100, {"rtc": (0.67, 100, 0.033), "async": (0.56, 100, 0.03)})
    b = block(tmp_path / "b.json", 100, {"rtc": (0.60, 50, 0.032), "async": (0.55, 100, 0.034)})
    # another delay point in the same file is not pooled into the 100 ms bars
    flat = json.loads(b.read_text()) | {"rtc.0ms.success_rate": 1.0, "rtc.0ms.episodes": 900}
    b.write_text(json.dumps(flat))
    png = tmp_path / "bars.png"
    r = bars(tmp_path, "--group", f"one={a}", "--group", f"both={a}+{b}", "--delay", "100", "--png", str(png))
    assert r.returncode == 0, r.stderr
    rows = {(ln.split()[0], ln.split()[1]): ln for ln in r.stdout.splitlines()[1:] if not ln.startswith("plot:")}
    assert set(rows) == {("one", "rtc"), ("one", "async"), ("both", "rtc"), ("both", "async")}
    lo, hi = wilson_interval(97, 150)
    assert "97/150" in rows[("both", "rtc")] and f"[{lo:.0%}, {hi:.0%}]" in rows[("both", "rtc")]
    assert rows[("both", "rtc")].endswith("3.3%, 3.2%") and "111/200" in rows[("both", "async")]
    assert "67/100" in rows[("one", "rtc")]
    w, h = png_size(png)
    assert w > 500 and h > 300 and png.stat().st_size > 10_000


def test_bad_groups_are_one_line_with_exit_2(tmp_path):
    a = block(tmp_path / "a.json", 100, {"rtc": (0.5, 10, 0.0)})
    for args, want in ((["--group", "nolabel"], "LABEL=JSON"), (["--group", f"x={tmp_path / 'none.json'}"], "no such file"),
                       (["--group", f"x={a}", "--delay", "20"], "no model at 20 ms in group 'x'")):
        r = bars(tmp_path, *args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and want in lines[0], (args, r.stderr)
