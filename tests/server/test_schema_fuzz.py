"""Schemathesis against the server's own OpenAPI schema (the dev extra installs it; the
test is skipped without it), on a real ``rnrdp-serve``: a small example budget of
schema-valid and schema-violating requests over both media types, plus its stateful
phase.  Every reply must be no 5xx, a documented status with a documented media type and
a body the schema admits; a schema-violating request must be refused; requests without
the API key must be refused.

Left out is ``positive_data_acceptance``: an ndarray's ``data`` must hold exactly
``prod(shape) * itemsize`` bytes, which a JSON Schema cannot say (the schema says it in
words), so a generated ndarray is refused though the schema admits it.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("schemathesis")

from rnrdp_server.testing import ServerProcess  # noqa: E402

HOOKS = Path(__file__).with_name("schemathesis_hooks.py")
CHECKS = "all"
EXCLUDED = "positive_data_acceptance"
EXAMPLES = 15  # per operation and phase: seconds, not minutes, on 2 cores
KEY = "fuzz-5b0e1c7a9d"


def _schemathesis() -> list[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "schemathesis.cli"]


@pytest.fixture(params=["keys, two models", "open, one model"])
def target(request, ckpts, tmp_path):
    args = ["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--torch-threads", "1", "--max-sessions", "2000"]
    headers = []
    if request.param.startswith("keys"):
        keys = tmp_path / "keys"
        keys.write_text(f"fuzzer:{KEY}\n")
        keys.chmod(0o600)
        args += ["--ckpt", f"{ckpts['dp']}:ddim8", "--api-keys", str(keys)]
        headers = ["-H", f"Authorization: Bearer {KEY}"]
    srv = ServerProcess(args).start()
    yield srv, headers
    assert srv.stop() == 0, srv.log_tail()


def test_schemathesis_finds_no_server_error_and_no_schema_mismatch(target, tmp_path):
    srv, headers = target
    env = dict(os.environ, SCHEMATHESIS_HOOKS=str(HOOKS))
    cmd = [
        *_schemathesis(), "run", f"{srv.http}/openapi.json", *headers,
        "--checks", CHECKS, "--exclude-checks", EXCLUDED,
        "--max-examples", str(EXAMPLES), "--seed", "0", "--workers", "1",
        "--no-color", "--report-dir", str(tmp_path / "report"),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-8000:]
    # it ran: every operation of the schema, hundreds of requests
    req = urllib.request.Request(f"{srv.http}/openapi.json", headers=dict([headers[1].split(": ", 1)]) if headers else {})
    ops = sum(len(v) for v in json.loads(urllib.request.urlopen(req, timeout=30).read())["paths"].values())
    lines = [line.strip() for line in out.splitlines()]
    selected = next(x for x in lines if x.startswith("Selected:")).split()[-1]
    tested = next(x for x in lines if x.startswith("Tested:")).split()[-1]
    assert selected == f"{ops}/{ops}" and tested == str(ops), (selected, tested, ops)
    counts = re.search(r"(\d+) generated, (\d+) passed", out)
    assert counts and int(counts.group(1)) > 300 and counts.group(1) == counts.group(2), out[-3000:]
    log = srv.log_tail(10_000_000)
    assert "Traceback" not in log and " ERROR " not in log, log[-4000:]
