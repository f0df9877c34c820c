"""`rnrdp-demos maniskill` end to end: plan 2 StackCube demos, replay, load them."""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest

from rnrdp.data import DatasetError, check_task, load_demos
from rnrdp_sim.demos import cli
from rnrdp_sim.demos.maniskill import demos_python, resolve_env_id


def _planner_python_or_skip():
    py = demos_python()
    if py is None:
        pytest.skip(".venv-demos/bin/python is missing: run scripts/setup-demos.sh to create it")
    probe = subprocess.run(
        [str(py), "-c", "import sapien; print(sapien.render.get_device_summary())"],
        capture_output=True, text=True, timeout=120,
    )
    no_device = (
        "SAPIEN finds no usable Vulkan device (ManiSkill needs one even for state obs); "
        "install Mesa >= 25 lavapipe with scripts/setup.sh"
    )
    if probe.returncode != 0:
        if "rendering device" in probe.stderr or "vk::" in probe.stderr:
            pytest.skip(no_device)
        pytest.skip(f".venv-demos cannot import sapien: {probe.stderr.strip()[-300:]}")
    if not re.search(r"Supported:\s*1", probe.stdout):
        pytest.skip(no_device)
    return py


def test_generate_two_stackcube_demos(tmp_path, capfd):
    _planner_python_or_skip()
    out = tmp_path / "stackcube"
    rc = cli.main(["maniskill", "--env", "StackCube", "--n", "2", "--out", str(out), "--seed", "0"])
    captured = capfd.readouterr()
    assert rc == 0, captured.err[-3000:]
    assert re.search(r"planned 2/\d+ successful", captured.err)
    assert re.search(r"demos/s", captured.err)
    final = out / "trajectory.state.pd_ee_delta_pos.physx_cpu.h5"
    assert final.is_file() and final.with_suffix(".json").is_file()
    assert str(final) in captured.out
    assert (out / "trajectory.h5").is_file()  # the planner's pd_joint_pos actions stay too

    demos = load_demos(final)
    assert demos.env_id == "StackCube-v1"
    assert demos.control_mode == "pd_ee_delta_pos"
    assert (demos.obs_dim, demos.act_dim) == (48, 4)
    assert len(demos.episodes) == 2
    for e in demos.episodes:
        assert len(e.obs) == len(e.actions) + 1
        assert len(e.actions) > 20  # a pick, lift and place takes ~100 control steps
        assert np.all(np.abs(e.actions) <= 1.0 + 1e-6)  # normalized delta-position actions
    check_task(demos, "StackCube-v1", "pd_ee_delta_pos")

    # The planner's own file has obs_mode="none" (an empty obs group): refused, with the fix.
    with pytest.raises(DatasetError, match=r"traj_0/obs.*obs_mode=state"):
        load_demos(out / "trajectory.h5")


def test_missing_planner_venv_says_how_to_fix(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RNRDP_DEMOS_PYTHON", str(tmp_path / "no-such-python"))
    rc = cli.main(["maniskill", "--n", "1", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "scripts/setup-demos.sh" in err and "numpy<2" in err


def test_env_names():
    assert resolve_env_id("StackCube") == "StackCube-v1"
    assert resolve_env_id("pickcube") == "PickCube-v1"
    assert resolve_env_id("PushCube-v1") == "PushCube-v1"
    with pytest.raises(ValueError, match="StackCube-v1"):
        resolve_env_id("OpenCabinetDrawer")


def test_cli_rejects_unknown_env(tmp_path, capsys):
    assert cli.main(["maniskill", "--env", "Nope", "--out", str(tmp_path)]) == 2
    assert "no motion-planning solution" in capsys.readouterr().err
