"""The Pen planner expert (MPPI on the simulator's state) and the seeds-in-processes option.

A Pen control step costs about 0.1 s on one core (32 rollouts of 20 steps), so the tests
run tens of steps, not whole episodes.
"""

import argparse

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
pytest.importorskip("minari")

from rnrdp_sim.demos import adroit  # noqa: E402
from rnrdp_sim.demos.adroit_pen import PenPlannerExpert  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = adroit.make_task_env("Pen")
    yield e
    e.close()


def _run(env, expert, seed, steps):
    obs, _ = env.reset(seed=seed)
    expert.reset(obs)
    acts, ok = [], False
    for _ in range(steps):
        a = expert.act(obs)
        acts.append(a)
        obs, _, _, _, info = env.step(a)
        ok = ok or bool(info["success"])
    return np.stack(acts), ok, obs


def test_pen_is_registered_with_its_planner_as_default():
    assert adroit.default_expert("Pen") == "planner"
    assert adroit.TASKS["Pen"]["expert"] == "rnrdp_sim.demos.adroit_pen:PenPlannerExpert"
    assert adroit.dataset_id_for("Pen") == "rnrdp/pen/planner-v0"
    assert adroit.dataset_id_for("Door") == "rnrdp/door/observed-v0"  # the others keep theirs
    p = argparse.ArgumentParser()
    adroit.add_arguments(p)
    args = p.parse_args(["--env", "Pen", "--expert", "observed", "--n", "1", "--eval-only", "--no-progress"])
    with pytest.raises(SystemExit, match="Pen has no observed expert"):
        adroit.run(args)


def test_planner_turns_the_pen_to_the_target(env):
    # seed 1's target is about 40 degrees from the rest pose: the pen must be turned
    obs, _ = env.reset(seed=1)
    assert float(obs[33:36] @ obs[36:39]) < 0.8
    acts, ok, obs = _run(env, PenPlannerExpert(env, seed=1), seed=1, steps=30)
    assert ok, float(obs[33:36] @ obs[36:39])
    assert acts.shape == (30, 24) and acts.dtype == np.float32
    assert np.abs(acts).max() <= 1.0
    assert obs[26] > 0.15  # still held up, not dropped


def test_planner_is_seeded_and_leaves_the_env_state_alone(env):
    a1, _, o1 = _run(env, PenPlannerExpert(env, seed=3), seed=3, steps=4)
    a2, _, o2 = _run(env, PenPlannerExpert(env, seed=3), seed=3, steps=4)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(o1, o2)
    a3, _, _ = _run(env, PenPlannerExpert(env, seed=4), seed=3, steps=4)
    assert not np.array_equal(a1, a3)
    # planning reads the env's state and rolls out on its own MjData: acting twice on one
    # state leaves the env where it was
    obs, _ = env.reset(seed=3)
    before = env.unwrapped.get_env_state()
    PenPlannerExpert(env, seed=3).act(obs)
    after = env.unwrapped.get_env_state()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])


def test_unknown_planner_params_are_named(env):
    with pytest.raises(ValueError, match="horizn"):
        PenPlannerExpert(env, params={"horizn": 5})


def test_workers_give_the_episodes_of_one_process():
    one, st1 = adroit.collect("Door", 2, 0, 3, progress=False)
    two, st2 = adroit.collect("Door", 2, 0, 3, progress=False, workers=2)
    assert [e.seed for e in one] == [e.seed for e in two] and len(one) == 2
    assert st1["attempts"] == st2["attempts"] and st1["successes"] == st2["successes"]
    for a, b in zip(one, two):
        np.testing.assert_array_equal(np.stack(a.actions), np.stack(b.actions))
        np.testing.assert_array_equal(np.stack(a.observations), np.stack(b.observations))
    with pytest.raises(ValueError, match="registered experts"):
        adroit.collect("Door", 1, 0, 1, progress=False, workers=2,
                       expert_factory=lambda env, s: PenPlannerExpert(env))
    p = argparse.ArgumentParser()
    adroit.add_arguments(p)
    args = p.parse_args(["--env", "Door", "--obs", "rgb", "--workers", "2", "--n", "1", "--no-progress"])
    with pytest.raises(SystemExit, match="--workers runs state demos only"):
        adroit.run(args)
