"""Stand-in PartNet-Mobility assets: their files, names and meta entries, and which models win.

The assets are written by ``.venv-ms2/bin/rnrdp-demos ms2-assets`` (the interpreter that
uses them) and read back here with the standard library; the choice between real and
stand-in models reads mani_skill2's own meta files, so it runs in .venv-ms2 too.
"""

from __future__ import annotations

import json
import os
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
MS2_BIN = ROOT / ".venv-ms2" / "bin"
MS2_PY = MS2_BIN / "python"
STANDIN_LABEL = "stand-in assets"

pytestmark = pytest.mark.skipif(not MS2_PY.exists(), reason=".venv-ms2 is absent: run scripts/setup-ms2.sh")


def write_standins(out: Path) -> dict[str, list[str]]:
    r = subprocess.run([str(MS2_BIN / "rnrdp-demos"), "ms2-assets", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    written = {}
    for line in r.stdout.splitlines():
        if STANDIN_LABEL in line:
            env_id, rest = line.split(": ", 1)
            written[env_id] = rest.split("(", 1)[1].split(")", 1)[0].split(", ")
    return written


def _urdf(path: Path):
    root = ET.parse(path).getroot()
    links = {ln.get("name"): [v.get("name") for v in ln.findall("visual")] for ln in root.findall("link")}
    joints = [(j.get("name"), j.get("type"), j.find("parent").get("link"), j.find("child").get("link"), j.find("limit"))
              for j in root.findall("joint")]
    for ln in root.findall("link"):
        for g in ln.iter("mesh"):
            mesh = path.parent / g.get("filename")
            text = mesh.read_text()
            assert text.count("\nv ") >= 8 and text.count("\nf ") >= 12, mesh
    return links, joints


def test_chairs_have_what_pushchair_classifies_by(tmp_path):
    written = write_standins(tmp_path)
    meta = json.loads((tmp_path / "partnet_mobility/meta/info_chair_rnrdp_standin.json").read_text())
    assert sorted(meta) == written["PushChair-v1"] and len(meta) >= 3
    for mid, entry in meta.items():
        links, joints = _urdf(tmp_path / "partnet_mobility/dataset" / mid / "mobility_fixed.urdf")
        names = {ln: " ".join(v) for ln, v in links.items()}
        seat = [ln for ln, v in names.items() if "seat" in v]
        support = [ln for ln, v in names.items() if "leg" in v or "foot" in v]
        wheels = [ln for ln, v in names.items() if "wheel" in v]
        assert len(seat) == 1 and len(support) == 1 and len(wheels) >= 4, names
        assert next(iter(links)) == support[0]  # the root link the env judges is the base
        swivel = [j for j in joints if j[3] == seat[0]]
        assert swivel and swivel[0][1] == "revolute" and "helper" in swivel[0][2]
        moving = [j for j in joints if j[1] != "fixed"]
        assert len(entry["initial_qpos"]) == len(moving)
        assert len(entry["position"]) == 3 and len(entry["rotation"]) == 4


def test_faucets_have_a_limited_revolute_switch(tmp_path):
    write_standins(tmp_path)
    meta = json.loads((tmp_path / "partnet_mobility/meta/info_faucet_rnrdp_standin.json").read_text())
    assert len(meta) >= 3
    for mid, entry in meta.items():
        links, joints = _urdf(tmp_path / "partnet_mobility/dataset" / mid / "mobility_cvx.urdf")
        switches = [s[0] for s in entry["semantics"] if s[2] == "switch"]
        assert switches
        for name in switches:
            (j,) = [j for j in joints if j[3] == name]
            assert j[1] == "revolute" and float(j[4].get("upper")) > float(j[4].get("lower"))
        assert entry["scale"] > 0 and len(entry["offset"]) == 3


def test_generator_cli_one_line_error_on_unwritable_dir(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = subprocess.run([str(MS2_BIN / "rnrdp-demos"), "ms2-assets", "--out", str(blocker / "sub")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "cannot write" in r.stderr and "Traceback" not in r.stderr


def test_real_models_are_preferred_and_left_alone(tmp_path):
    write_standins(tmp_path)
    real = tmp_path / "partnet_mobility/dataset/3001"  # an id from mani_skill2's own info_chair_train.json
    real.mkdir(parents=True)
    (real / "mobility_fixed.urdf").write_text("<robot name='real'/>")
    code = ("import json, sys\nfrom rnrdp_sim.ms2_assets import models_for\n"
            "m = models_for('PushChair-v1'); f = models_for('TurnFaucet-v0')\n"
            "print(json.dumps([m.label, m.ids, f.label, f.ids]))\n")
    r = subprocess.run([str(MS2_PY), "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60,
                       env=dict(os.environ, MS2_ASSET_DIR=str(tmp_path)))
    assert r.returncode == 0, r.stderr[-2000:]
    chair_label, chair_ids, faucet_label, faucet_ids = json.loads(r.stdout.strip().splitlines()[-1])
    assert chair_label == "PartNet-Mobility" and chair_ids == ["3001"]
    assert faucet_label == STANDIN_LABEL and faucet_ids == ["rnrdp-faucet-0", "rnrdp-faucet-1", "rnrdp-faucet-2"]
    assert (real / "mobility_fixed.urdf").read_text() == "<robot name='real'/>"
