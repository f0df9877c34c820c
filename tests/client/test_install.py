"""The client package installs on its own (``client/pyproject.toml``) and works from there
with nothing of the project beside it: no ``rnrdp``, no ``rnrdp_server``, no torch."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy
import pytest

CLIENT = Path(__file__).resolve().parents[2] / "client"


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """``./client`` built and installed alone into a fresh target folder (no network)."""
    tmp = tmp_path_factory.mktemp("client-install")
    # build from a copy: an in-tree build leaves build/ and *.egg-info beside the sources
    src = tmp / "src"
    shutil.copytree(CLIENT, src, ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info"))
    target = tmp / "target"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index", "--no-cache-dir",
         "--disable-pip-version-check", "--quiet", "--target", str(target), str(src)],
        capture_output=True, text=True, timeout=300, env={**os.environ, "PIP_NO_INPUT": "1"},
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return target


def _isolated(target: Path, code: str) -> subprocess.CompletedProcess:
    """``code`` in a Python that sees the stdlib, ``target`` and numpy's and msgpack's
    folder, nothing else (-I: no environment or user site; -S: no .pth hooks, so the
    editable install of the whole project cannot slip in)."""
    deps = list(dict.fromkeys(str(Path(m.__file__).resolve().parents[1]) for m in (numpy, msgpack)))
    prelude = f"import sys\nsys.path[:0] = {[str(target), *deps]!r}\n"
    return subprocess.run([sys.executable, "-I", "-S", "-c", prelude + code], capture_output=True, text=True, timeout=120)


def test_the_installed_package_holds_every_module(installed):
    shipped = {p.name for p in (installed / "rnrdp_client").glob("*.py")}
    assert shipped == {p.name for p in (CLIENT / "rnrdp_client").glob("*.py")}
    meta = next(installed.glob("rnrdp_client-*.dist-info")) / "METADATA"
    requires = [line for line in meta.read_text().splitlines() if line.startswith("Requires-Dist:")]
    assert any(r.startswith("Requires-Dist: numpy") for r in requires), requires
    assert any(r.startswith("Requires-Dist: msgpack") for r in requires), requires
    # zenoh only with the extra
    assert [r for r in requires if "zenoh" in r] and all('extra == "zenoh"' in r for r in requires if "zenoh" in r)


def test_the_installed_client_imports_alone_without_torch(installed):
    code = (
        "import importlib, pkgutil\n"
        "import rnrdp_client\n"
        f"assert rnrdp_client.__file__.startswith({str(installed)!r}), rnrdp_client.__file__\n"
        "for m in pkgutil.iter_modules(rnrdp_client.__path__):\n"
        "    importlib.import_module('rnrdp_client.' + m.name)\n"
        "from rnrdp_client import PolicyClient, ZenohOptions, Transport, list_models\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('rnrdp', 'rnrdp_server', 'rnrdp_sim', 'zenoh')]\n"
        "try:\n"
        "    import rnrdp_server\n"
        "except ImportError:\n"
        "    print('ok')\n"
    )
    r = _isolated(installed, code)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr


def test_the_installed_client_acts_on_a_real_server(installed, server):
    code = (
        "import numpy as np\n"
        "from rnrdp_client import PolicyClient\n"
        f"with PolicyClient({server.http!r}, seed=3) as pc:\n"
        "    a = pc.act(np.zeros(4, np.float32))\n"
        "    assert a.shape == (2,) and a.dtype == np.float32 and pc.last_timing['nfe'] == 6\n"
        "assert 'torch' not in sys.modules\n"
        "print('ok')\n"
    )
    r = _isolated(installed, code)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr
