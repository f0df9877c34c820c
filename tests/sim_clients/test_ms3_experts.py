"""The ManiSkill3 scripted experts (:mod:`rnrdp_sim.ms3_experts`) in the real RollBall and
PushT envs, and ``rnrdp-demos ms3`` writing demos that ``load_demos`` reads.  About 25 s on
one core (the PushT episodes some 4 s of it)."""

from __future__ import annotations

import re

import numpy as np
import pytest

pytest.importorskip("mani_skill")
pytest.importorskip("h5py")

from rnrdp.data import check_task, load_demos  # noqa: E402
from rnrdp_sim.demos import cli  # noqa: E402
from rnrdp_sim.envs import EnvUnavailable, make_env, resolve_env  # noqa: E402
from rnrdp_sim.ms3_experts import PushTExpert, RollBallExpert, expert_for, run_episode  # noqa: E402

SEEDS = range(6)


def _real_env(task: str):
    """The task's real ManiSkill3 env for a module fixture (skipped without Vulkan)."""
    try:
        env = make_env(resolve_env(task))
    except EnvUnavailable as e:
        pytest.skip(str(e).splitlines()[0])
    yield env
    env.close()


def _assert_expert_episodes(env, episodes, dims: tuple[int, int, int]) -> None:
    """The env's (obs, action, max steps) sizes, at most one seed lost (a lost seed means
    the expert or the env changed), and every episode's shapes and action bounds."""
    assert (env.obs_dim, env.action_dim, env.max_episode_steps) == dims
    ok = [success for _, _, success in episodes]
    assert sum(ok) >= len(episodes) - 1, ok
    for obs, actions, _ in episodes:
        assert obs.shape == (len(actions) + 1, dims[0]) and actions.shape[1] == dims[1]
        assert np.all(np.abs(actions) <= 1.0)


@pytest.fixture(scope="module")
def rollball():
    yield from _real_env("RollBall")


@pytest.fixture(scope="module")
def episodes(rollball):
    expert = expert_for("RollBall-v1", rollball)
    return [run_episode(rollball, expert, s) for s in SEEDS]


def test_rollball_expert_succeeds_in_the_real_env(rollball, episodes):
    _assert_expert_episodes(rollball, episodes, (44, 4, 80))  # 94% on seeds 0-199
    for _, actions, success in episodes:
        if success:
            assert len(actions) < 80


def test_actions_are_a_function_of_the_observation_alone(episodes):
    # A fresh expert, never reset and never stepped, answers every recorded observation
    # with the recorded action: no timer, counter or hidden state went into them.
    fresh = RollBallExpert()
    for obs, actions, _ in episodes[:2]:
        again = np.stack([np.clip(fresh.act(o), -1.0, 1.0) for o in obs[:-1]])
        np.testing.assert_allclose(again, actions, atol=1e-6)


def test_ms3_subcommand_writes_demos_load_demos_reads(tmp_path, capfd):
    out = tmp_path / "rollball"
    rc = cli.main(["ms3", "--env", "RollBall", "--n", "2", "--out", str(out), "--seed", "0", "--no-progress"])
    captured = capfd.readouterr()
    assert rc == 0, captured.err
    assert re.search(r"RollBall-v1 scripted expert: 2/\d+ successful \(\d+\.\d%\) in [\d.]+ s \([\d.]+ demos/s\)",
                     captured.err)
    demos = load_demos(out / "trajectory.h5")
    assert (demos.obs_dim, demos.act_dim, len(demos.episodes)) == (44, 4, 2)
    assert (demos.env_id, demos.control_mode) == ("RollBall-v1", "pd_ee_delta_pos")
    check_task(demos, "RollBall-v1", "pd_ee_delta_pos")
    for ep in demos.episodes:
        assert ep.obs.shape == (len(ep.actions) + 1, 44)


def test_ms3_subcommand_refuses_a_task_without_an_expert(capfd):
    rc = cli.main(["ms3", "--env", "StackCube", "--n", "1", "--out", "unused", "--no-progress"])
    err = capfd.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "'StackCube-v1'" in err


def test_perturbed_episode_records_clean_expert_actions(rollball):
    # DART-style: the env ran noisy actions, the file keeps what the expert asked for
    obs, actions, _ = run_episode(rollball, RollBallExpert(), 0, max_steps=12, perturb=0.2)
    again = np.stack([np.clip(RollBallExpert().act(o), -1.0, 1.0) for o in obs[:-1]])
    np.testing.assert_allclose(again, actions, atol=1e-6)
    clean, _, _ = run_episode(rollball, RollBallExpert(), 0, max_steps=12)
    assert not np.allclose(clean, obs)  # the noise did reach the env


PUSHT_SEEDS = range(6)


@pytest.fixture(scope="module")
def pusht():
    yield from _real_env("PushT")


@pytest.fixture(scope="module")
def pusht_episodes(pusht):
    expert = expert_for("PushT-v1", pusht)
    return [run_episode(pusht, expert, s) for s in PUSHT_SEEDS]


def test_pusht_expert_succeeds_in_the_real_env(pusht, pusht_episodes):
    # panda_stick has no gripper: pd_ee_delta_pose is 6-dim (xyz, rotation vector)
    _assert_expert_episodes(pusht, pusht_episodes, (31, 6, 100))  # 95% on seeds 0-99, all of 0-5
    for obs, _, success in pusht_episodes:
        if success:  # the T ends on the goal (T position obs[24:26], goal obs[21:23])
            assert np.linalg.norm(obs[-1, 24:26] - obs[-1, 21:23]) < 0.02


def test_pusht_actions_are_a_function_of_the_observation_alone(pusht_episodes):
    fresh = PushTExpert()
    for obs, actions, _ in pusht_episodes[:2]:
        again = np.stack([np.clip(fresh.act(o), -1.0, 1.0) for o in obs[:-1]])
        np.testing.assert_allclose(again, actions, atol=1e-6)
