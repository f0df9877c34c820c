"""``rnrdp-demos adroit`` ends by printing the ``rnrdp-train`` command that fits the dataset
it wrote, and that command trains on it (issue 12).  One real Door episode, a few seconds."""

import shlex
from pathlib import Path

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
pytest.importorskip("minari")
pytest.importorskip("torch")

from rnrdp_sim.demos import cli  # noqa: E402

TINY = ["--iters", "1", "--batch-size", "4", "--down-dims", "16,32,64", "-f", "6", "--precision", "fp32",
        "--diag-windows", "0", "--no-progress", "--warmup-steps", "1"]


def test_adroit_prints_the_train_command_that_fits(tmp_path, capsys):
    root = tmp_path / "demos"
    assert cli.main(["adroit", "--env", "Door", "--n", "1", "--seed", "0", "--out", str(root), "--no-progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("train on it: rnrdp-train "), lines
    cmd = shlex.split(lines[-1].removeprefix("train on it: ").split("  (")[0])
    assert cmd[0] == "rnrdp-train" and Path(cmd[cmd.index("--data") + 1]) == root / "rnrdp" / "door" / "observed-v0"
    assert cmd[cmd.index("--task") + 1] == "Door" and cmd[cmd.index("--out") + 1] == "door-rnrdp.pt"

    from rnrdp.checkpoint import load_checkpoint
    from rnrdp.train import cli as train_cli

    argv = cmd[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "door.pt")
    assert train_cli.main([*argv, *TINY]) == 0
    c = load_checkpoint(tmp_path / "door.pt").config
    assert (c.env_id, c.obs_dim, c.action_dim, c.kind) == ("AdroitHandDoor-v1", 39, 28, "rnrdp")
