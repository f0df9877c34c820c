"""One scripted-expert episode, shared by the ManiSkill2 and ManiSkill3 experts
(:mod:`rnrdp_sim.ms2_experts`, :mod:`rnrdp_sim.ms3_experts`).  numpy only: it runs in either
simulator's interpreter."""

from __future__ import annotations

import numpy as np


def run_episode(env, expert, seed: int, max_steps: int | None = None,
                perturb: float = 0.0) -> tuple[np.ndarray, np.ndarray, bool]:
    """One expert episode on a :class:`~rnrdp_sim.envs.SimEnv` from ``seed``: observations
    (T+1 rows), actions (T rows), success.  It stops at the first successful step, as
    ManiSkill's own demonstrations do.

    ``perturb`` > 0 (DART-style, as ``rnrdp-demos adroit --perturb``): the env executes the
    expert's action plus Gaussian noise of that standard deviation (seeded by ``seed``) while
    the episode records the expert's clean action, so the demos show it recovering from
    states off its own path."""
    obs = env.reset(seed)
    expert.reset()
    noise = np.random.default_rng([int(seed), 0x0DA27]) if perturb > 0 else None
    observations, actions, success = [obs], [], False
    for _ in range(max_steps or env.max_episode_steps):
        a = env.clip(expert.act(obs))
        executed = a if noise is None else env.clip(a + noise.normal(0.0, perturb, a.shape))
        out = env.step(executed)
        obs = out.obs
        observations.append(obs)
        actions.append(a)
        if out.success:
            success = True
            break
        if out.terminated or out.truncated:
            break
    return np.stack(observations).astype(np.float32), np.stack(actions).astype(np.float32), success
