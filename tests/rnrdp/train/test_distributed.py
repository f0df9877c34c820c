"""``rnrdp-train`` under torchrun: 2 CPU ranks (gloo) end with identical weights, and the
single-process CLI trains, checkpoints and resumes."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from rnrdp.checkpoint import load_checkpoint

VENV_BIN = Path(sys.executable).parent
TINY = ["--down-dims", "16,32,64", "--step-embed-dim", "16", "--buffer-size", "6", "--warmup-steps", "2"]


@pytest.fixture(scope="module")
def d4rl_file(tmp_path_factory):
    """A D4RL-style flat HDF5 (observations, actions, terminals, timeouts)."""
    rng = np.random.default_rng(0)
    n = 120
    path = tmp_path_factory.mktemp("d4rl") / "toy.hdf5"
    with h5py.File(path, "w") as h5:
        h5["observations"] = rng.normal(size=(n, 3)).astype(np.float32)
        h5["actions"] = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
        terminals = np.zeros(n, bool)
        terminals[[39, 79]] = True
        h5["terminals"] = terminals
        timeouts = np.zeros(n, bool)
        timeouts[-1] = True
        h5["timeouts"] = timeouts
    return path


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}


def test_two_gloo_ranks_hold_identical_weights(tmp_path, d4rl_file):
    out = tmp_path / "ddp.pt"
    cmd = [
        str(VENV_BIN / "torchrun"), "--standalone", "--nproc-per-node", "2",
        "-m", "rnrdp.train.cli", "--data", str(d4rl_file), "--task", "toy", "--env-id", "Toy-v0",
        "--policy", "rnrdp", "--out", str(out), "--iters", "4", "--batch-size", "8", "--device", "cpu",
        "--no-progress", *TINY,
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=_env())
    assert r.returncode == 0, r.stdout + r.stderr
    digests = dict(re.findall(r"\[rank (\d)\] final weights digest: ([0-9a-f]{64})", r.stdout + r.stderr))
    assert set(digests) == {"0", "1"}, r.stdout + r.stderr
    assert digests["0"] == digests["1"]
    ck = load_checkpoint(out)  # written once, by rank 0
    assert ck.provenance["world_size"] == 2 and ck.provenance["iterations"] == 4


def test_cli_trains_checkpoints_and_resumes(tmp_path, d4rl_file):
    out = tmp_path / "toy.pt"
    base = [
        sys.executable, "-m", "rnrdp.train.cli", "--data", str(d4rl_file), "--task", "toy", "--env-id", "Toy-v0",
        "--policy", "dp", "--out", str(out), "--batch-size", "8", "--device", "cpu", "--ckpt-every", "3",
        "--no-progress", "--action-horizon", "4", *TINY,
    ]
    r = subprocess.run([*base, "--iters", "3"], capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["iterations"] == 3
    assert load_checkpoint(out).provenance["iterations"] == 3
    r = subprocess.run([*base, "--iters", "6", "--resume"], capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 0, r.stderr
    ck = load_checkpoint(out)
    assert ck.provenance["iterations"] == 6
    assert ck.config.kind == "dp" and ck.config.action_horizon == 4 and ck.config.env_id == "Toy-v0"
    assert len(ck.provenance["data_sha256"]) == 64


def test_cli_refuses_demos_of_another_task(tmp_path):
    """A ManiSkill json naming another env is refused with a message naming both."""
    h5p = tmp_path / "traj.h5"
    with h5py.File(h5p, "w") as h5:
        g = h5.create_group("traj_0")
        g["obs"] = np.zeros((4, 48), np.float32)
        g["actions"] = np.zeros((3, 4), np.float32)
    (tmp_path / "traj.json").write_text(json.dumps({
        "env_info": {"env_id": "PushCube-v1", "env_kwargs": {"control_mode": "pd_ee_delta_pos", "obs_mode": "state"}},
        "episodes": [{"episode_id": 0, "elapsed_steps": 3}],
    }))
    r = subprocess.run(
        [sys.executable, "-m", "rnrdp.train.cli", "--data", str(h5p), "--task", "StackCube", "--out",
         str(tmp_path / "x.pt"), "--iters", "1"],
        capture_output=True, text=True, timeout=120, env=_env(),
    )
    assert r.returncode == 2
    assert "PushCube-v1" in r.stderr and "StackCube-v1" in r.stderr
    assert not (tmp_path / "x.pt").exists()
