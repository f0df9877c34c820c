"""The observation-driven Adroit Hammer expert drives the nail in, its action is a pure
function of the current observation, and ``rnrdp-demos adroit --env Hammer`` writes a
Minari dataset that loads.

Four real 400-step episodes (two here, two from the CLI), about 0.3 s each on one core.
"""

import os

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
minari = pytest.importorskip("minari")

from rnrdp_sim.demos import adroit, cli  # noqa: E402
from rnrdp_sim.demos.adroit_hammer import HammerObsExpert  # noqa: E402

SEEDS = (0, 1)  # verified: the nail is in by about step 105 on both


@pytest.fixture(scope="module")
def env():
    env = adroit.make_task_env("Hammer")
    yield env
    env.close()


@pytest.fixture(scope="module")
def episodes(env):
    return {s: adroit.rollout(env, HammerObsExpert(env), seed=s) for s in SEEDS}


def test_hammer_expert_drives_the_nail_in(env, episodes):
    for seed, ep in episodes.items():
        assert ep.success, f"seed {seed}: nail not driven in"
        assert ep.first_success < 150
        obs = np.stack(ep.observations)
        assert obs.shape == (401, 46)
        assert obs[0, 26] == 0.0 and obs[-1, 26] > 0.081  # nail insertion (m); success needs 0.081
        assert all(ep.successes[ep.first_success + 1:])  # it stays in
        # once the nail is in, the expert only holds on, then rests: it never goes back for the hammer
        expert = HammerObsExpert(env)
        assert {expert.phase(o) for o in obs[ep.first_success + 5::10]} <= {"done", "rest"}
        acts = np.stack(ep.actions)
        assert acts.shape == (400, 26) and acts.dtype == np.float32
        assert np.all(np.abs(acts) <= 1.0)


def test_hammer_expert_is_a_function_of_the_observation(env, episodes):
    obs = np.stack(episodes[0].observations)
    picks = obs[[0, 25, 50, 75, 95, 150, 300]]
    a, b = HammerObsExpert(env), HammerObsExpert(env)
    assert [a.phase(o) for o in picks] == ["reach", "close", "lift", "align", "press", "done", "rest"]
    b.reset(obs[0])
    first = np.stack([a.act(o) for o in picks])
    # a fresh expert, and the same expert again in reverse order, give identical actions
    np.testing.assert_array_equal(first, np.stack([b.act(o) for o in picks]))
    np.testing.assert_array_equal(first[::-1], np.stack([a.act(o) for o in picks[::-1]]))
    # the env's own simulation state does not enter either
    env.reset(seed=7)
    np.testing.assert_array_equal(np.stack([a.act(o) for o in picks]), first)
    # and the recorded episode is exactly what the expert answers to its observations
    np.testing.assert_array_equal(np.stack([b.act(o) for o in obs[:-1:20]]),
                                  np.stack(episodes[0].actions)[::20])


def test_cli_writes_a_hammer_dataset_that_loads(tmp_path, capsys):
    argv = ["adroit", "--env", "Hammer", "--n", "2", "--seed", "0", "--out", str(tmp_path), "--no-progress"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "AdroitHandHammer-v1 (observed expert): success rate 100.0% (2/2" in out
    path = tmp_path / "rnrdp" / "hammer" / "observed-v0"
    assert (path / "data" / "main_data.hdf5").is_file()
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        ds = minari.load_dataset("rnrdp/hammer/observed-v0")
        assert ds.total_episodes == 2 and ds.total_steps == 800
        assert ds.spec.env_spec.id == "AdroitHandHammer-v1"
        assert ds.spec.env_spec.max_episode_steps == 400
        for ep in ds.iterate_episodes():
            assert ep.observations.shape == (401, 46) and ep.actions.shape == (400, 26)
            assert ep.infos["success"].any() and not ep.infos["success"][0]
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
