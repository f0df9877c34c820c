"""The scripted Adroit experts (Relocate, Door) and their Minari dataset writer.

Fast (a few 300/400-step episodes, about 0.3-0.5 s each on one core).
"""

import argparse
import os

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mujoco")
minari = pytest.importorskip("minari")
h5py = pytest.importorskip("h5py")

from rnrdp_sim.demos import adroit  # noqa: E402
from rnrdp_sim.demos.adroit_relocate import RelocateObsExpert, RelocateTimedExpert  # noqa: E402

RelocateExpert = RelocateObsExpert  # the default expert


class IdleExpert:
    """Holds the start pose: never succeeds (used to check the success filter)."""

    def __init__(self, env):
        self.env = env

    def reset(self, obs):
        pass

    def act(self, obs):
        return np.zeros(self.env.action_space.shape, dtype=np.float32)


def test_relocate_expert_succeeds_and_is_deterministic():
    env = adroit.make_task_env("Relocate")
    a = adroit.rollout(env, RelocateExpert(env), seed=3)
    adroit.rollout(env, RelocateExpert(env), seed=4)  # other history in between
    b = adroit.rollout(env, RelocateExpert(env), seed=3)
    assert a.success and a.first_success is not None
    assert len(a.actions) == 400  # the paper's episode length, not the registry's 200
    np.testing.assert_array_equal(np.stack(a.actions), np.stack(b.actions))
    acts = np.stack(a.actions)
    assert np.all(np.abs(acts) <= 1.0)
    # smooth enough to imitate: the only jumps are the fingers closing on the ball, a few
    # steps of one episode
    jumps = np.abs(np.diff(acts, axis=0))
    assert jumps.max() < 0.45
    assert len(np.unique(np.where(jumps > 0.15)[0])) <= 5


@pytest.mark.parametrize("seed", [11, 57])
def test_relocate_observed_expert_succeeds(seed):
    env = adroit.make_task_env("Relocate")
    ep = adroit.rollout(env, RelocateObsExpert(env), seed=seed)
    assert ep.success


def test_relocate_observed_expert_is_a_function_of_the_observation():
    """Same observation, same action: on fresh experts, and after other observations in
    between (no timer, integrator or warm start carries over)."""
    env = adroit.make_task_env("Relocate")
    ep = adroit.rollout(env, RelocateObsExpert(env), seed=5)
    obs = np.stack(ep.observations)
    probe = [0, 120, 200, 330]  # reach, grasp, carry, hold: several phases
    a = RelocateObsExpert(env)
    first = [a.act(obs[t]) for t in probe]
    b = RelocateObsExpert(env)
    for t in range(0, len(obs), 7):
        b.act(obs[t])
    again = [b.act(obs[t]) for t in reversed(probe)][::-1]
    for x, y in zip(first, again):
        np.testing.assert_array_equal(x, y)
    # and it really reads the observation: moving the ball changes the action
    moved = obs[0].copy()
    moved[30:33] += np.array([0.05, -0.05, 0.0])
    assert np.abs(a.act(moved) - first[0]).max() > 1e-3
    # the recorded demo actions are exactly what the expert computes from the observations
    np.testing.assert_array_equal(np.stack(ep.actions)[probe], np.stack(first))


def test_relocate_timed_expert_still_succeeds():
    env = adroit.make_task_env("Relocate")
    assert adroit.rollout(env, RelocateTimedExpert(env), seed=3).success


def test_door_timed_expert_one_episode():
    from rnrdp_sim.demos.adroit_door import DoorTimedExpert

    env = adroit.make_task_env("Door")
    ep = adroit.rollout(env, DoorTimedExpert(env), seed=1)
    assert ep.success and len(ep.actions) == 300
    assert np.stack(ep.observations).shape == (301, 39)
    assert np.stack(ep.actions).shape == (300, 28)


def test_only_successful_episodes_are_written(tmp_path):
    # Odd seeds get an idle expert that cannot succeed: they must be dropped.
    factory = lambda env, s: RelocateExpert(env) if s % 2 == 0 else IdleExpert(env)  # noqa: E731
    kept, st = adroit.collect("Relocate", n=2, seed=10, max_attempts=4,
                              expert_factory=factory, progress=False)
    assert [ep.seed for ep in kept] == [10, 12]
    assert st["attempts"] == 3 and st["successes"] == 2
    did = "rnrdp/relocate/test-v0"
    path = adroit.write_dataset(kept, st["env"], did, str(tmp_path), "Relocate")
    assert path == tmp_path / "rnrdp" / "relocate" / "test-v0"

    with h5py.File(path / "data" / "main_data.hdf5", "r") as f:
        assert sorted(f.keys()) == ["episode_0", "episode_1"]
        for k, seed in zip(("episode_0", "episode_1"), (10, 12)):
            ep = f[k]
            assert int(ep.attrs["seed"]) == seed
            assert ep["observations"].shape == (401, 39)
            assert ep["actions"].shape == (400, 30)
            for key in ("rewards", "terminations", "truncations"):
                assert ep[key].shape == (400,)
            assert ep["infos/success"].shape == (401,)
            assert bool(ep["infos/success"][:].any())
            assert ep["infos/state/qpos"].shape == (401, 36)
            assert bool(ep["truncations"][-1])

    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        ds = minari.load_dataset(did)
        assert ds.total_episodes == 2 and ds.total_steps == 800
        assert ds.spec.env_spec.id == "AdroitHandRelocate-v1"
        assert ds.spec.env_spec.max_episode_steps == 400
        for ep in ds.iterate_episodes():
            assert ep.observations.shape == (401, 39) and ep.actions.shape == (400, 30)
            assert ep.infos["success"].any()
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = old

    with pytest.raises(FileExistsError):
        adroit.write_dataset(kept, st["env"], did, str(tmp_path), "Relocate")


def test_cli_hook_eval_only(capsys):
    p = argparse.ArgumentParser()
    adroit.add_arguments(p)
    args = p.parse_args(["--env", "Relocate", "--n", "1", "--seed", "5", "--eval-only",
                         "--no-progress"])
    assert adroit.run(args) == 0
    out = capsys.readouterr().out
    assert "success rate 100.0% (1/1" in out and "s per episode" in out


def test_perturbed_rollout_records_clean_actions_off_the_clean_path():
    """DART-style demos: the env executes noisy actions, the episode records the expert's
    clean ones, so the recorded states leave the unperturbed path; seeded, so repeatable."""
    env = adroit.make_task_env("Relocate")
    clean = adroit.rollout(env, RelocateExpert(env), seed=3)
    noisy = adroit.rollout(env, RelocateExpert(env), seed=3, perturb=0.01)
    again = adroit.rollout(env, RelocateExpert(env), seed=3, perturb=0.01)
    obs_c, obs_n = np.stack(clean.observations), np.stack(noisy.observations)
    assert obs_c.shape == obs_n.shape
    np.testing.assert_array_equal(obs_c[0], obs_n[0])  # same start
    assert np.abs(obs_n[50:] - obs_c[50:]).max() > 1e-3  # the noise moved the states
    np.testing.assert_array_equal(obs_n, np.stack(again.observations))
    # the recorded actions are the expert's answers to the states it saw: in range, and
    # not those of the clean run
    acts = np.stack(noisy.actions)
    assert np.all(np.abs(acts) <= 1.0) and not np.array_equal(acts, np.stack(clean.actions))
    assert noisy.success  # at this noise level the expert still recovers


def test_perturb_out_of_range_is_refused():
    p = argparse.ArgumentParser()
    adroit.add_arguments(p)
    with pytest.raises(SystemExit, match="--perturb must be in"):
        adroit.run(p.parse_args(["--env", "Relocate", "--n", "1", "--perturb", "2", "--eval-only"]))


def _first_side(env, obs, seed: int) -> int:
    from rnrdp_sim.demos.adroit_relocate import RelocateMultimodalExpert

    e = RelocateMultimodalExpert(env, seed=seed)
    e.reset(obs)
    e.plan(obs)
    return e.sides[0][1]


def test_relocate_multimodal_expert_holds_two_modes_for_one_observation():
    """The same start, two draws of the hidden side: the same first observation gets two
    actions, the two episodes part by several cm and both succeed; the observed expert
    gives that observation one action (a unimodal demo)."""
    from rnrdp_sim.demos.adroit_relocate import RelocateMultimodalExpert

    env = adroit.make_task_env("Relocate")
    obs0, _ = env.reset(seed=7)
    seeds: dict[int, int] = {}
    for s in range(40):
        seeds.setdefault(_first_side(env, obs0, s), s)
    assert set(seeds) == {-1, 1}  # both sides are drawn
    eps = {side: adroit.rollout(env, RelocateMultimodalExpert(env, seed=s), seed=7) for side, s in seeds.items()}
    assert all(ep.success for ep in eps.values())
    (o1, a1), (o2, a2) = ((np.stack(eps[k].observations), np.stack(eps[k].actions)) for k in (1, -1))
    np.testing.assert_array_equal(o1[0], o2[0])
    assert np.abs(a1[0] - a2[0]).max() > 0.01  # one observation, two actions
    apart = np.abs(o1[:150, 30:33] - o2[:150, 30:33]).max()  # the palm-ball vectors part during the reach
    assert apart > 0.05, apart
    again = RelocateMultimodalExpert(env, seed=seeds[1])
    assert np.array_equal(np.stack(adroit.rollout(env, again, seed=7).actions), a1)  # the seed fixes the draws
    one = RelocateObsExpert(env)
    np.testing.assert_array_equal(one.act(obs0), RelocateObsExpert(env).act(obs0))


@pytest.mark.parametrize("task, cls, start, cut, steps, min_apart", [
    ("Door", "adroit_door:DoorMultimodalExpert", 3, slice(29, 32), 60, 0.03),  # the palm on the way in
    ("Hammer", "adroit_hammer:HammerMultimodalExpert", 3, slice(33, 36), 80, 0.03),  # the palm on the reach
])
def test_door_and_hammer_multimodal_experts_hold_two_modes_for_one_observation(task, cls, start, cut, steps, min_apart):
    """Two draws of the approach's side from one start give that first observation two
    actions, palm paths several cm apart, and both succeed; the seed fixes the draws, and
    each approach records its side."""
    import importlib

    mod, name = cls.split(":")
    Expert = getattr(importlib.import_module(f"rnrdp_sim.demos.{mod}"), name)
    env = adroit.make_task_env(task)
    obs0, _ = env.reset(seed=start)
    by_side: dict[int, int] = {}
    for s in range(40):
        e = Expert(env, seed=s)
        e.reset(obs0)
        e.act(obs0)
        by_side.setdefault(e.sides[0][1], s)
    assert set(by_side) == {-1, 1}
    eps = {side: adroit.rollout(env, Expert(env, seed=s), seed=start) for side, s in by_side.items()}
    assert all(ep.success for ep in eps.values())
    (o1, a1), (o2, a2) = ((np.stack(eps[k].observations), np.stack(eps[k].actions)) for k in (1, -1))
    np.testing.assert_array_equal(o1[0], o2[0])
    assert np.abs(a1[0] - a2[0]).max() > 0.01  # one observation, two actions
    apart = np.abs(o1[:steps, cut] - o2[:steps, cut]).max()
    assert apart > min_apart, apart
    again = Expert(env, seed=by_side[1])
    assert np.array_equal(np.stack(adroit.rollout(env, again, seed=start).actions), a1)


def test_multimodal_runs_from_the_cli_and_an_expert_a_task_lacks_is_refused(capsys):
    p = argparse.ArgumentParser()
    adroit.add_arguments(p)
    args = p.parse_args(["--env", "Relocate", "--expert", "multimodal", "--n", "1", "--seed", "5", "--eval-only",
                         "--no-progress"])
    assert adroit.run(args) == 0
    assert "(multimodal expert): success rate 100.0% (1/1" in capsys.readouterr().out
    args.env, args.expert = "Hammer", "timed"
    with pytest.raises(SystemExit, match="Hammer has no timed expert"):
        adroit.run(args)
