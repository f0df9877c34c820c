"""bench/chaos.py end to end, through its CLI: real replicas behind a real Zenoh router, real
SIGTERMs and SIGKILLs.  SIGTERM must cost nothing; SIGKILL may lose sessions, and the bench
must count what it lost without failing the run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rnrdp_server.testing import make_checkpoint


ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("chaos") / "tiny.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=8)


def chaos(tmp_path: Path, ckpt: str, *args: str) -> tuple[int, str, dict]:
    out = tmp_path / "chaos.json"
    r = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "chaos.py"), "--ckpt", ckpt, "--replicas", "2", "--sessions", "4",
         "--fixed-gap", "--no-progress", "--json", str(out), "--logs", str(tmp_path / "logs"), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert out.is_file(), r.stdout + r.stderr[-3000:]
    return r.returncode, r.stdout, json.loads(out.read_text())


def test_sigterm_loses_nothing_and_sigkill_losses_are_counted(tiny, tmp_path):
    """One short run with both kinds of event, alternating (a fixed gap): the
    SIGTERMs cost nothing, the SIGKILLs' losses are counted and allowed (exit 0)."""
    rc, text, s = chaos(tmp_path, tiny, "--minutes", str(20 / 60), "--mean-gap-s", "2", "--alternate")
    assert rc == 0, text  # SIGKILL may lose sessions: not a failed run
    assert s["events_sigterm"] >= 1 and s["events_kill9"] >= 1, text
    assert s["failed_acts_sigterm"] == 0 and s["reladders_sigterm"] == 0, text
    assert s["drain_lost_sigterm"] == 0 and s["sigterm_exit_nonzero"] == 0, text
    assert s["saved_sigterm"] == 0, text  # the other replica took every session it was offered
    # the killed replica's sessions were re-created elsewhere (or their acts failed): counted
    assert s["reladders_kill9"] + s["failed_acts_kill9"] + s["outages_kill9"] > 0, text
    # --max-batch 1: every action is the in-process twin's, bit for bit (a re-created
    # session's against a twin started on its re-creation observation)
    assert s["divergent_all"] == 0 and s["max_abs_delta"] == 0.0, text
    assert s["acts_all"] > 4 * 20 * 10 and s["verdict_ok"] is True and "verdict: ok" in text
