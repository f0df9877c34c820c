import importlib.util
import struct
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture
def bench_script():
    """``bench_script(name)``: ``bench/<name>.py`` loaded as a module (bench/ is no package)."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load


@pytest.fixture
def png_size():
    """``png_size(path)``: width and height from a PNG's IHDR chunk, after checking the
    signature and chunk type."""

    def size(path: Path) -> tuple[int, int]:
        b = Path(path).read_bytes()
        assert b[:8] == b"\x89PNG\r\n\x1a\n" and b[12:16] == b"IHDR", path
        return struct.unpack(">II", b[16:24])

    return size
