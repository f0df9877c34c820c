"""The docs site builds with ``mkdocs build --strict`` (every link, anchor and docstring
reference resolved), README.md stays a short front page, and the runnable loops on the
pages run as written against a real ``rnrdp-serve`` of the shipped checkpoints on loopback
(episodes cut to 20 steps)."""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
CKPT = ROOT / "checkpoints" / "door-rnrdp"
VIS_CKPT = ROOT / "checkpoints" / "door-rgb-rnrdp"
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
HAVE_MKDOCS = all(importlib.util.find_spec(m) for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers"))


def section(text: str, heading: str) -> str:
    """The body of a ``## heading`` section, up to the next level-2 heading."""
    assert f"\n## {heading}\n" in text, heading
    return text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


def python_block(text: str) -> str:
    m = re.search(r"```python\n(.*?)```", text, re.DOTALL)
    assert m, "no python block in the section"
    return m.group(1)


def pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


# ------------------------------------------------------------------------- the site builds


@pytest.mark.skipif(not HAVE_MKDOCS, reason="mkdocs, mkdocs-material or mkdocstrings[python] not installed "
                    "(pip install -e '.[docs]')")
def test_mkdocs_build_strict_renders_every_page(tmp_path):
    site = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)], check=False,
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env={**ENV, "NO_MKDOCS_2_WARNING": "1"})
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    for page in pages():
        rel = page.relative_to(DOCS).with_suffix("")
        html = site / (rel.parent if rel.name == "index" else rel) / "index.html"
        assert html.is_file(), f"{page} was not rendered"
    client = (site / "client" / "index.html").read_text()
    assert "AdroitHandDoor-v1" in client and "ladder the buffer before the clock starts" in client, \
        "the README's loop is not included in the client page"
    # the reference is generated from the docstrings, not a placeholder
    assert "RelayPolicy" in (site / "reference" / "rnrdp" / "index.html").read_text()
    assert "PolicyClient" in (site / "reference" / "client" / "index.html").read_text()
    assert "rnrdp_server.cli" in (site / "reference" / "server" / "index.html").read_text()
    # offline: the theme must not pull fonts from Google at view time
    assert "fonts.googleapis.com" not in (site / "index.html").read_text()


# ------------------------------------------------------------------- README and page shape


def test_readme_is_a_short_front_page_with_the_commands_first():
    text = README.read_text()
    lines = text.splitlines()
    assert len(lines) <= 170, len(lines)
    long = [i + 1 for i, ln in enumerate(lines) if len(ln) > 100]
    assert not long, f"README lines over 100 characters: {long}"
    first_block = re.search(r"```bash\n(.*?)```", text, re.DOTALL).group(1)
    # exactly the two commands: set up and run the main job; set up and pass the tests
    commands = [ln.split("#", 1)[0].strip() for ln in first_block.splitlines() if ln.split("#", 1)[0].strip()]
    assert commands == ["bash scripts/quickstart.sh", "bash scripts/test.sh"], commands
    assert "bash scripts/test.sh --fast" in text
    assert "99.8%" in text and "96.8%" in text  # the headline Door result over 400 episodes


def test_readme_and_page_links_point_at_files_that_exist():
    folder_readmes = [ROOT / d / "README.md" for d in ("server", "sim_clients", "deploy")]
    for doc in [README, *folder_readmes, *pages()]:
        text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.DOTALL)
        for href in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", href) or href.startswith("#"):
                continue
            target = (doc.parent / href.split("#", 1)[0]).resolve()
            assert target.exists(), f"{doc.relative_to(ROOT)} links to missing {href}"


def test_every_python_block_on_the_pages_parses():
    for doc in [README, *pages()]:
        for i, code in enumerate(re.findall(r"```python\n(.*?)```", doc.read_text(), re.DOTALL)):
            try:
                ast.parse(code)
            except SyntaxError as e:  # pragma: no cover - the assertion message is the point
                pytest.fail(f"{doc.relative_to(ROOT)} python block {i}: {e}")


def test_every_result_page_is_a_dated_note():
    notes = sorted(p for p in (DOCS / "results").glob("*.md") if p.name != "index.md")
    assert len(notes) >= 8
    index = (DOCS / "results" / "index.md").read_text()
    for p in notes:
        m = re.match(r"(\d{4}-\d{2}-\d{2})-", p.name)
        assert m, f"{p.name} does not start with its date"
        head = p.read_text()[:600]
        assert "Dated note" in head and m.group(1) in head, f"{p.name} has no dated note header"
        assert p.name in index, f"{p.name} is not listed in results/index.md"


# ------------------------------------------------------------- the loops run, as written


def robot_snippet() -> str:
    return python_block(section(README.read_text(), "Your own robot"))


def visual_page() -> str:
    return (DOCS / "visual.md").read_text()


@pytest.mark.sim  # an Adroit env and a real server, started in the test body
@pytest.mark.skipif(not CKPT.exists(), reason="needs the shipped checkpoints/door-rnrdp")
def test_your_own_robot_loop_runs_against_a_real_server():
    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("mujoco")
    from rnrdp_server.testing import ServerProcess

    code = robot_snippet()
    for must in ("gym.register_envs(gymnasium_robotics)", 'gym.make("AdroitHandDoor-v1", max_episode_steps=300)',
                 'PolicyClient("http://127.0.0.1:8000"'):
        assert must in code, must
    with ServerProcess(["--ckpt", str(CKPT), "--http", "127.0.0.1:0"], env=ENV) as srv:
        code = code.replace("http://127.0.0.1:8000", srv.http).replace("max_episode_steps=300", "max_episode_steps=20")
        r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.fullmatch(r"success: (True|False); last act \d+\.\d ms, 1 NFE\n", r.stdout), r.stdout


@pytest.mark.sim  # an Adroit env and a real server, started in the test body
@pytest.mark.skipif(not VIS_CKPT.exists(), reason="needs the shipped checkpoints/door-rgb-rnrdp")
def test_visual_policies_camera_loop_runs_against_a_real_server():
    pytest.importorskip("gymnasium_robotics")
    pytest.importorskip("mujoco")
    from rnrdp_server.testing import ServerProcess

    code = python_block(section(visual_page(), "Visual policies"))
    assert "rnrdp-serve --ckpt\ncheckpoints/door-rgb-rnrdp`" in visual_page()
    with ServerProcess(["--ckpt", str(VIS_CKPT), "--http", "127.0.0.1:0"], env=ENV) as srv:  # served as door-rgb-rnrdp
        code = code.replace("http://127.0.0.1:8000", srv.http).replace("max_episode_steps=300", "max_episode_steps=20")
        r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    assert lines[0] == "{'shape': [84, 84, 3], 'dtype': 'uint8'}", r.stdout
    assert re.fullmatch(r"success: (True|False); last act \d+\.\d ms", lines[1]), r.stdout
