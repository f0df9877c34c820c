"""``ruff check`` with the rules of ``[tool.ruff]`` in pyproject.toml passes over the code
(every file: the section has no per-file exceptions)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def ruff(*args: str) -> subprocess.CompletedProcess:
    try:
        import ruff as _  # noqa: F401
    except ImportError:
        pytest.fail("ruff is not installed: it is in the dev extra (pip install -e '.[dev]')")
    return subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_ruff_check_passes():
    r = ruff("--output-format", "concise")
    assert r.returncode == 0, r.stdout + r.stderr
