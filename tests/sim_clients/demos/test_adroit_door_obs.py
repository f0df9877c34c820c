"""The observation-driven Adroit Door expert: it opens the door, and its action is a
pure function of the current observation (no timers, no integrators, no memory).

Three 300-step episodes, about 1 s each on one core.
"""

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
pytest.importorskip("minari")

from rnrdp_sim.demos import adroit  # noqa: E402
from rnrdp_sim.demos.adroit_door import DoorObsExpert  # noqa: E402


@pytest.fixture(scope="module")
def env():
    env = adroit.make_task_env("Door")
    yield env
    env.close()


@pytest.fixture(scope="module")
def episodes(env):
    return {s: adroit.rollout(env, DoorObsExpert(env), seed=s) for s in (0, 1, 2)}


def test_door_obs_expert_opens_the_door(episodes):
    for seed, ep in episodes.items():
        assert ep.success, f"seed {seed}: door not opened"
        assert len(ep.actions) == 300  # TASKS["Door"] episode length
        acts = np.stack(ep.actions)
        assert acts.shape == (300, 28) and acts.dtype == np.float32
        assert np.all(np.abs(acts) <= 1.0)
        # smooth: a few larger steps at phase changes, no chatter
        steps = np.abs(np.diff(acts, axis=0)).max(axis=1)
        assert steps.max() < 1.0 and np.mean(steps > 0.3) < 0.05


def test_door_obs_expert_is_a_function_of_the_observation(env, episodes):
    obs = np.stack(episodes[0].observations)
    picks = obs[[0, 40, 60, 80, 120, 150, 200, 280]]
    a, b = DoorObsExpert(env), DoorObsExpert(env)
    assert len({a.phase(o) for o in picks}) >= 5  # reach, slide, grip, turn, pull, ..., push
    b.reset(obs[0])
    first = [a.act(o) for o in picks]
    # a fresh expert, and the same expert again in reverse order, give identical actions
    np.testing.assert_array_equal(np.stack(first), np.stack([b.act(o) for o in picks]))
    np.testing.assert_array_equal(np.stack(first[::-1]), np.stack([a.act(o) for o in picks[::-1]]))
    # A, then B, then A again
    for i in range(len(picks) - 1):
        x, y = picks[i], picks[i + 1]
        ax = a.act(x)
        a.act(y)
        np.testing.assert_array_equal(a.act(x), ax)
    # the action does not depend on the env's own simulation state either
    env.reset(seed=7)
    np.testing.assert_array_equal(np.stack([a.act(o) for o in picks]), np.stack(first))
    # and the recorded episode is exactly what the expert answers to its observations
    np.testing.assert_array_equal(np.stack([a.act(o) for o in obs[:-1:25]]),
                                  np.stack(episodes[0].actions)[::25])
