"""Sampling-based planner expert for ``AdroitHandPen-v1`` (model-predictive path integral).

The pen lies across the palm, along world +x; the target is the pen's rest pose turned by
Euler angles drawn from [-1, 1] rad about x and y, so most targets stand the pen well up
out of the palm.  Success is the pen within 7.5 cm of its start and its axis within about
18 degrees of the target's (``cos > 0.95``), at any step.  A scripted feedback controller
reaches 14 of seeds 0-49: it cannot keep a steep pen in the hand without finger gaiting
(``docs/results/2026-12-24-hammer.md``).  So this expert plans instead of scripting.

``PenPlannerExpert`` is MPPI (Williams et al. 2017) on the env's own MuJoCo model: at
every control step it reads the full physics state, rolls ``samples`` perturbed copies of
its action plan ``horizon`` control steps ahead with ``mujoco.rollout`` on a private
``MjData``, scores each by

    sum over every other step of  w_t * (-cos(pen, target) + dist_weight * |pen - start|
                                         + drop_penalty * [pen below 7.5 cm])

(``w_t`` rising from 1 to 2 over the horizon: later steps weigh more), and executes the
first action of the exponentially weighted mean plan (temperature ``lam``).  The plan
shifts by one step to warm-start the next call.  The perturbations are Gaussian at
``knot`` -step knots, linearly interpolated, so candidate plans are smooth: white noise
per step makes the executed actions jitter, which a cloned policy would have to learn.

The expert is not a function of the observation alone (it sees hand velocities and its
warm-started plan), so the learnability check is what says whether its demos clone.
It is seeded per episode (``seed``), so the same seed gives the same demo.
"""

from __future__ import annotations

import numpy as np

try:  # the experts need MuJoCo; importing this module should not
    import mujoco
    from mujoco import rollout as mj_rollout
except ImportError:  # pragma: no cover - exercised only without the extra
    mujoco = mj_rollout = None

PARAMS = dict(samples=32, horizon=20, sigma=0.4, lam=0.05, knot=8, dist_weight=30.0,
              drop_penalty=5.0, drop_z=0.075, cost_every=2)


class PenPlannerExpert:
    """MPPI on the simulator's state; ``act(obs) -> (24,)`` actions in [-1, 1]."""

    def __init__(self, env, seed: int = 0, params: dict | None = None):
        self.env = env
        self.u = env.unwrapped
        self.p = dict(PARAMS, **(params or {}))
        unknown = set(self.p) - set(PARAMS)
        if unknown:
            raise ValueError(f"unknown PenPlannerExpert params {sorted(unknown)} (known: {sorted(PARAMS)})")
        self.seed = int(seed)
        self.model = self.u.model
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nstate = mujoco.mj_stateSize(self.model, self.spec)
        self.scratch = mujoco.MjData(self.model)  # rollouts and cost kinematics, never the env's data
        self.nu = self.model.nu
        self.frame_skip = int(self.u.frame_skip)
        self.reset(None)

    def reset(self, obs):
        self.rng = np.random.default_rng([self.seed, 0x9E7])
        self.plan = np.zeros((self.p["horizon"], self.nu))

    def _noise(self) -> np.ndarray:
        """(K, H, nu) perturbations: Gaussian at every ``knot``-th step, linear in between."""
        K, H, knot = self.p["samples"], self.p["horizon"], self.p["knot"]
        n_knots = H // knot + 2
        knots = self.rng.normal(0.0, self.p["sigma"], (K, n_knots, self.nu))
        pos = np.arange(H) / knot
        i = np.floor(pos).astype(int)
        frac = (pos - i)[None, :, None]
        eps = knots[:, i] * (1 - frac) + knots[:, i + 1] * frac
        eps[0] = 0.0  # the warm-started plan itself is always a candidate
        return eps

    def _costs(self, states: np.ndarray) -> np.ndarray:
        """(K,) costs of rollouts ``states`` (K, H * frame_skip, nstate)."""
        m, d, u, p = self.model, self.scratch, self.u, self.p
        K, T, _ = states.shape
        steps = range(self.frame_skip - 1, T, self.frame_skip * p["cost_every"])
        c = np.zeros(K)
        for k in range(K):
            for t in steps:
                mujoco.mj_setState(m, d, states[k, t], self.spec)
                mujoco.mj_kinematics(m, d)
                pen = (d.site_xpos[u.obj_t_site_id] - d.site_xpos[u.obj_b_site_id]) / u.pen_length
                tar = (d.site_xpos[u.tar_t_site_id] - d.site_xpos[u.tar_b_site_id]) / u.tar_length
                pos = d.xpos[u.obj_body_id]
                dist = float(np.linalg.norm(pos - d.site_xpos[u.eps_ball_site_id]))
                drop = p["drop_penalty"] if pos[2] < p["drop_z"] else 0.0
                c[k] += (1.0 + t / T) * (-float(pen @ tar) + p["dist_weight"] * dist + drop)
        return c

    def act(self, obs):
        u, p = self.u, self.p
        state = np.empty(self.nstate)
        mujoco.mj_getState(self.model, u.data, state, self.spec)
        cand = np.clip(self.plan[None] + self._noise(), -1.0, 1.0)  # (K, H, nu)
        ctrl = np.repeat(u.act_mean + cand * u.act_rng, self.frame_skip, axis=1)
        states, _ = mj_rollout.rollout(self.model, self.scratch, state, ctrl)
        c = self._costs(states)
        w = np.exp(-(c - c.min()) / p["lam"])
        self.plan = np.einsum("k,khu->hu", w / w.sum(), cand)
        a = self.plan[0].astype(np.float32)
        self.plan = np.concatenate([self.plan[1:], self.plan[-1:]])
        return a
