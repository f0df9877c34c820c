"""README's "Your own robot" loop runs as written, against a real ``rnrdp-serve`` of the
shipped Door checkpoint on loopback (episodes cut to 20 steps)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")

from rnrdp_server.testing import ServerProcess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints" / "door-rnrdp.pt"
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def robot_snippet() -> str:
    text = (ROOT / "README.md").read_text()
    assert "\n## Your own robot\n" in text
    section = text.split("\n## Your own robot\n", 1)[1].split("\n## ", 1)[0]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "no python block in the section"
    return m.group(1)


@pytest.mark.skipif(not CKPT.exists(), reason="needs the shipped checkpoints/door-rnrdp.pt")
def test_your_own_robot_loop_runs_against_a_real_server():
    code = robot_snippet()
    for must in ("gym.register_envs(gymnasium_robotics)", 'gym.make("AdroitHandDoor-v1", max_episode_steps=300)',
                 'PolicyClient("http://127.0.0.1:8000"'):
        assert must in code, must
    with ServerProcess(["--ckpt", str(CKPT), "--http", "127.0.0.1:0"], env=ENV) as srv:
        code = code.replace("http://127.0.0.1:8000", srv.http).replace("max_episode_steps=300", "max_episode_steps=20")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.fullmatch(r"success: (True|False); last act \d+\.\d ms, 1 NFE\n", r.stdout), r.stdout


VIS_CKPT = ROOT / "checkpoints" / "door-rgb-rnrdp.pt"


def visual_snippet() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Visual policies\n", 1)[1].split("\n## ", 1)[0]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "no python block in the Visual policies section"
    return m.group(1)


@pytest.mark.skipif(not VIS_CKPT.exists(), reason="needs the shipped checkpoints/door-rgb-rnrdp.pt")
def test_visual_policies_camera_loop_runs_against_a_real_server():
    code = visual_snippet()
    assert "rnrdp-serve --ckpt\ncheckpoints/door-rgb-rnrdp.pt`" in (ROOT / "README.md").read_text()
    with ServerProcess(["--ckpt", str(VIS_CKPT), "--http", "127.0.0.1:0"], env=ENV) as srv:  # served as door-rgb-rnrdp
        code = code.replace("http://127.0.0.1:8000", srv.http).replace("max_episode_steps=300", "max_episode_steps=20")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    assert lines[0] == "{'shape': [84, 84, 3], 'dtype': 'uint8'}", r.stdout
    assert re.fullmatch(r"success: (True|False); last act \d+\.\d ms", lines[1]), r.stdout
