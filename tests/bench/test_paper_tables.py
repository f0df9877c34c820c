"""bench/paper_tables.py: evaluation files folded into cells, re-collection merges, and the
page puts each cell's interval beside the paper's number."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rnrdp_sim.inprocess import EvalResult

ROOT = Path(__file__).resolve().parents[2]


def _inprocess(path: Path, k: int, n: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    r = EvalResult(model="m", env_id="AdroitHandRelocate-v1", episodes=n, successes=k, returns=[1.0] * n,
                   first_success=[None] * n, nfe_per_action=1.0, seconds=1.0)
    path.write_text(json.dumps(r.to_dict()))


def _tiny_checkpoint(out: Path) -> dict:
    """A real (tiny) RNR-DP checkpoint with its buffer-use diagnostic; returns its provenance."""
    import numpy as np

    from rnrdp.checkpoint import load_checkpoint
    from rnrdp.config import PolicyConfig, TrainConfig
    from rnrdp.data import Episode
    from rnrdp.train.loop import train

    rng = np.random.default_rng(0)
    eps = [Episode(obs=rng.normal(size=(30, 3)).astype(np.float32),
                   actions=rng.uniform(-1, 1, size=(30, 2)).astype(np.float32)) for _ in range(4)]
    cfg = PolicyConfig(kind="rnrdp", obs_dim=3, action_dim=2, buffer_size=6, down_dims=(16, 32, 64),
                       step_embed_dim=16, task="toy")
    train(cfg, TrainConfig(iters=3, batch_size=8, warmup_steps=1, ckpt_every=0, diag_windows=16), eps, out,
          device="cpu", progress=False)
    return load_checkpoint(out).provenance


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "bench" / "paper_tables.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_collect_then_render_fills_each_table_from_every_source(tmp_path):
    runs, measured = tmp_path / "runs", tmp_path / "docs" / "measured.json"
    _inprocess(runs / "relocate" / "rnrdp.json", 92, 100)
    _inprocess(runs / "relocate" / "dp-ddpm.json", 96, 100)
    _inprocess(runs / "door-rgb" / "rnrdp@1000.json", 9, 50)  # two blocks of seeds, one cell
    _inprocess(runs / "door-rgb" / "rnrdp@1050.json", 16, 50)
    _inprocess(runs / "ablate" / "relocate-4000" / "linear.json", 3, 100)
    _inprocess(runs / "ablate" / "relocate-4000" / "base.json", 70, 100)
    _inprocess(runs / "ablate" / "relocate-4000" / "base-seed1.json", 60, 100)
    _inprocess(runs / "ablate" / "relocate-4000" / "base-noise-init.json", 50, 100)  # reads base.pt
    prov = _tiny_checkpoint(runs / "ablate" / "relocate-4000" / "base.pt")
    served = runs / "served" / "stackcube-v0-dp-ddim4-sync"  # the keys eval-shipped's report.json holds
    served.mkdir(parents=True)
    (served / "report.json").write_text(json.dumps({"success_rate": 0.5, "settings": {"episodes": 50}}))
    (runs / "served" / "stackcube-v0-dp-ddim4-realtime").mkdir()  # real time: not a paper cell
    _inprocess(runs / "sc12k" / "rnrdp.json", 1, 2)  # another run's folder, not a task: ignored
    r = _run("collect", runs, "--into", measured)
    assert r.returncode == 0, r.stderr
    cells = json.loads(measured.read_text())
    assert set(cells) == {"relocate/rnrdp", "relocate/dp-ddpm", "stackcube-v0/dp-ddim4", "door-rgb/rnrdp",
                          "ablate-relocate-4000/linear", "ablate-relocate-4000/base",
                          "ablate-relocate-4000/base-seed1", "ablate-relocate-4000/base-noise-init"}
    assert (cells["stackcube-v0/dp-ddim4"]["successes"], cells["stackcube-v0/dp-ddim4"]["episodes"]) == (25, 50)
    ratio = prov["buffer_use"]["ratio"]
    assert cells["ablate-relocate-4000/base"]["buffer_ratio"] == ratio
    assert cells["ablate-relocate-4000/base-noise-init"]["buffer_ratio"] == ratio  # the base's network
    assert cells["ablate-relocate-4000/base"]["final_loss"] == prov["final_loss"]
    assert "buffer_ratio" not in cells["ablate-relocate-4000/linear"]  # no checkpoint beside it
    assert (cells["door-rgb/rnrdp"]["successes"], cells["door-rgb/rnrdp"]["episodes"]) == (25, 100)
    assert cells["relocate/rnrdp"]["how"] == "in process" and cells["stackcube-v0/dp-ddim4"]["how"] == "served"

    # a second collection from another folder keeps the first's cells and replaces a re-measured one
    _inprocess(tmp_path / "more" / "relocate" / "rnrdp.json", 95, 100)
    _inprocess(tmp_path / "more" / "hammer" / "rnrdp.json", 100, 100)
    assert _run("collect", tmp_path / "more", "--into", measured).returncode == 0
    cells = json.loads(measured.read_text())
    assert cells["relocate/rnrdp"]["successes"] == 95 and "relocate/dp-ddpm" in cells and "hammer/rnrdp" in cells

    page, png = tmp_path / "docs" / "page.md", tmp_path / "docs" / "page.png"
    r = _run("render", measured, "--out", page, "--png", png)
    assert r.returncode == 0, r.stderr
    text = page.read_text()
    assert '!!! note "Dated note"' in text
    sections = {part.split("\n", 1)[0]: part for part in text.split("\n## ")[1:]}
    resp = sections["Response-sensitive tasks (the paper's Table 1 and the SDP table)"]
    regular = sections["Regular tasks (the paper's Table 3, the SDP table)"]

    def row(section: str, method: str) -> str:
        return next(ln for ln in section.splitlines() if ln.startswith(f"| {method} |"))

    assert "**95%** [89, 98] (100)<br>paper 58.5%" in row(resp, "RNR-DP")  # Relocate, ours beside the paper's
    assert "**96%** [90, 98] (100)<br>paper 42.2%" in row(resp, "DP (DDPM-100)")
    assert "**50%** [37, 63] (50)<br>paper 95.9%" in row(regular, "DP-DDIM-4")  # StackCube (MS2)
    assert "–<br>paper 21.4%" in row(regular, "CP-1")  # the paper's row is kept where we have no cell
    assert not any(ln.startswith("| CP-1 |") for ln in resp.splitlines())  # no cell and no paper number
    assert "**100%** [96, 100] (100)<br>paper 13.9%" in row(regular, "RNR-DP")  # Hammer
    assert "**25%** [18, 34] (100)<br>paper 12.2%" in row(sections["Camera observations (the paper's Table 2)"], "RNR-DP")
    abl = next(v for k, v in sections.items() if k.startswith("Ablations: Relocate, 4000"))
    assert "| linear | schedule: 100% linear | **3%** [1, 8] (100) | – | – | – | 32.3% (100% Linear) |" in abl
    assert "| **70%** [60, 78] (100) | **60%** [50, 69] (100) | **65%** [58, 71] (200) | "
    f"{ratio:.2f} | 58.5%" in abl  # the base
    assert "our base (sample) against the paper's \"Action\" row (15.4%)" in abl
    assert png.stat().st_size > 5000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_missing_inputs_are_one_line_errors(tmp_path):
    r = _run("render", tmp_path / "none.json", "--out", tmp_path / "p.md")
    assert r.returncode == 1 and "no measured cells" in r.stderr and "Traceback" not in r.stderr
    r = _run("collect", tmp_path / "nowhere")
    assert r.returncode == 1 and "no folder" in r.stderr
