"""The learnability check (``rnrdp-demos check``) on ManiSkill3 RollBall demos: 3 expert
episodes, an MLP regressor fitted for a few hundred iterations, one held-out seed closed loop
in the real env beside the expert.  About 20 s on one core."""

from __future__ import annotations

import json
import re

import pytest

pytest.importorskip("mani_skill")
pytest.importorskip("torch")

from rnrdp_sim.demos import cli, learnability  # noqa: E402
from rnrdp_sim.envs import EnvUnavailable, make_env, resolve_env  # noqa: E402

LINE = re.compile(
    r"learnability: MLP regressor (\d+)/(\d+) held-out seeds \((\d+)%\), expert (\d+)/(\d+); "
    r"fit mse (\S+), held-out mse (\S+) \(mean-action mse (\S+)\), (\d+) iterations in \d+ s"
)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    try:
        make_env(resolve_env("RollBall")).close()
    except EnvUnavailable as e:
        pytest.skip(str(e).splitlines()[0])
    out = tmp_path_factory.mktemp("rollball")
    assert cli.main(["ms3", "--env", "RollBall", "--n", "3", "--out", str(out), "--no-progress"]) == 0
    return out


def test_check_runs_on_rollball_demos(demos):
    r = learnability.check_learnability(demos, "RollBall", minutes=None, max_iters=300, seeds=[7000],
                                        progress=False)
    assert r["env_id"] == "RollBall-v1" and r["episodes"] == 1 and r["expert_episodes"] == 1
    assert r["expert"] == "rnrdp_sim.ms3_experts:RollBallExpert"
    assert r["expert_successes"] == 1  # the expert wins seed 7000
    assert r["train_episodes"] == 2 and r["heldout_episodes"] == 1 and r["iterations"] == 300
    assert r["fit_mse"] < 0.5 * r["mean_mse"]
    assert LINE.fullmatch(learnability.format_result(r))


def test_check_subcommand_finds_the_task_from_the_file(demos, capsys, tmp_path):
    out_json = tmp_path / "r.json"
    rc = cli.main(["check", "--data", str(demos / "trajectory.h5"), "--iters", "50", "--seeds", "7000",
                   "--no-expert", "--no-progress", "--json", str(out_json)])
    assert rc == 0
    assert re.search(r"learnability: MLP regressor [01]/1 held-out seeds", capsys.readouterr().out)
    assert json.loads(out_json.read_text())["task"] == "RollBall"


def test_check_refuses_demos_of_another_task(demos, capsys):
    rc = cli.main(["check", "--data", str(demos), "--env", "Relocate", "--iters", "1", "--seeds", "7000",
                   "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert "RollBall-v1" in err and "AdroitHandRelocate-v1" in err
