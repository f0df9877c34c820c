"""The whole product end to end: demos -> rnrdp-train -> checkpoint -> rnrdp-serve ->
rnrdp-client report, with real Adroit Relocate demos from the project's expert."""

import json
import os
import subprocess
import sys
from pathlib import Path

from rnrdp.checkpoint import load_checkpoint
from rnrdp.data import load_demos
from rnrdp_server.testing import ServerProcess

BIN = Path(sys.executable).parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def run(args, timeout=300):
    r = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=ENV)
    assert r.returncode == 0, f"{args[0]} failed:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def test_demos_train_serve_client(tmp_path):
    demos = tmp_path / "demos"
    run([str(BIN / "rnrdp-demos"), "adroit", "--env", "Relocate", "--n", "2", "--seed", "0", "--out", str(demos),
         "--no-progress"])
    dataset = demos / "rnrdp" / "relocate" / "observed-v0"
    ds = load_demos(dataset)
    assert len(ds) == 2 and ds.env_id == "AdroitHandRelocate-v1" and (ds.obs_dim, ds.act_dim) == (39, 30)

    ckpt = tmp_path / "relocate.pt"
    run([str(BIN / "rnrdp-train"), "--data", str(dataset), "--task", "Relocate", "--policy", "rnrdp",
         "--out", str(ckpt), "--iters", "4", "--batch-size", "8", "--device", "cpu", "-f", "8",
         "--down-dims", "16,32,64", "--step-embed-dim", "16", "--warmup-steps", "2", "--no-progress"])
    ck = load_checkpoint(ckpt)
    assert ck.config.env_id == "AdroitHandRelocate-v1" and ck.config.buffer_size == 8
    assert ck.provenance["data_sha256"] == ds.sha256 and ck.provenance["iterations"] == 4

    out = tmp_path / "report"
    with ServerProcess(["--ckpt", str(ckpt), "--http", "127.0.0.1:0"], env=ENV) as srv:
        run([str(BIN / "rnrdp-client"), "--env", "Relocate", "--server", srv.http, "--episodes", "1",
             "--max-steps", "15", "--seed", "3", "--out", str(out), "--no-progress"])
    report = json.loads((out / "report.json").read_text())
    assert report["model"]["name"] == "relocate-rnrdp" and report["policy_kind"] == "rnrdp"
    assert report["latency_ms"]["n"] == 15 and report["nfe_per_action"] == 1.0
    assert (out / "latency_timeline.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
