"""Shared pieces of the scripted Adroit experts: kinematics, IK and actuator maps.

The Adroit arm actuators are affine position servos, ``force = g * ctrl - k * q``
(``g = 500``, ``k = 200`` for the six arm joints), so the joint settles at
``q = 2.5 * ctrl`` minus the gravity sag.  The experts therefore plan *joint*
targets with inverse kinematics on a private copy of the model and convert
them into controls with gravity compensation and a little extra stiffness.
The fingers are servos with ``g = k`` (position = control), and the wrist
likewise with ``g = k = 10``.
"""

from __future__ import annotations

import numpy as np

try:  # the experts need MuJoCo; importing this module should not
    import mujoco
except ImportError:  # pragma: no cover - exercised only without the extra
    mujoco = None


def make_env(env_id: str, max_episode_steps: int, **kwargs):
    """Make a gymnasium-robotics Adroit env (registering the package's envs)."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(env_id, max_episode_steps=max_episode_steps, **kwargs)


def ramp(x: float, lo: float, hi: float) -> float:
    """0 below ``lo``, 1 above ``hi``, linear between: the experts' soft phase blends."""
    return float(np.clip((x - lo) / (hi - lo), 0.0, 1.0))


def cap(v: np.ndarray, n_max: float) -> np.ndarray:
    """``v`` scaled down to norm ``n_max`` if it is longer: the experts' capped steps."""
    n = float(np.linalg.norm(v))
    return v * (n_max / n) if n > n_max else v


def rot_err(R: np.ndarray, R_des: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector taking R to R_des (world frame)."""
    return 0.5 * (
        np.cross(R[:, 0], R_des[:, 0])
        + np.cross(R[:, 1], R_des[:, 1])
        + np.cross(R[:, 2], R_des[:, 2])
    )


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class KinematicIK:
    """Damped least-squares IK for a site's position and a body's orientation.

    Works on a private ``MjData`` so the simulation is never touched.  Only the
    joints listed in ``dofs`` move (hinge/slide joints whose qpos and dof
    indices coincide, true for the Adroit arm and wrist).
    """

    def __init__(self, model, site: str, body: str, dofs, q_nominal=None,
                 w_rot: float = 0.3, w_null=0.02, damping: float = 1e-3):
        self.m = model
        self.d = mujoco.MjData(model)
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        self.dofs = np.asarray(dofs, dtype=int)
        self.lo = model.jnt_range[self.dofs, 0].copy()
        self.hi = model.jnt_range[self.dofs, 1].copy()
        self.q_nom = np.zeros(len(self.dofs)) if q_nominal is None else np.asarray(q_nominal, float)
        self.w_rot = w_rot
        self.w_null = w_null
        self.damping = damping
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def fk(self, q_full: np.ndarray):
        self.d.qpos[:] = q_full
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)
        return self.d.site_xpos[self.site].copy(), self.d.xmat[self.body].reshape(3, 3).copy()

    def solve(self, q_full: np.ndarray, p_des: np.ndarray, R_des: np.ndarray | None,
              iters: int = 8, lo=None, hi=None) -> np.ndarray:
        """Return a full qpos whose ``dofs`` entries move the site toward p_des."""
        q = np.array(q_full, dtype=float)
        lo = self.lo if lo is None else lo
        hi = self.hi if hi is None else hi
        n = len(self.dofs)
        for _ in range(iters):
            p, R = self.fk(q)
            mujoco.mj_jacSite(self.m, self.d, self._jp, None, self.site)
            ep = p_des - p
            if R_des is not None:
                mujoco.mj_jacBody(self.m, self.d, None, self._jr, self.body)
                er = rot_err(R, R_des)
                J = np.vstack([self._jp[:, self.dofs], self.w_rot * self._jr[:, self.dofs]])
                e = np.concatenate([ep, self.w_rot * er])
            else:
                J = self._jp[:, self.dofs]
                e = ep
            # Null-space pull toward the nominal posture as extra weighted rows.
            qd = q[self.dofs]
            w_null = np.broadcast_to(np.asarray(self.w_null, dtype=float), (n,))
            J = np.vstack([J, np.diag(w_null)])
            e = np.concatenate([e, w_null * (self.q_nom - qd)])
            # Joints pinned at a limit and pushed outward are dropped and the
            # step re-solved with the rest (a small active-set loop).
            free = np.ones(n, dtype=bool)
            dq = np.zeros(n)
            for _ in range(3):
                Jf = J[:, free]
                dq[:] = 0.0
                dq[free] = np.linalg.solve(Jf.T @ Jf + self.damping * np.eye(int(free.sum())), Jf.T @ e)
                out = ((qd + dq < lo) & (dq < 0)) | ((qd + dq > hi) & (dq > 0))
                pinned = out & (((qd <= lo + 1e-9) & (dq < 0)) | ((qd >= hi - 1e-9) & (dq > 0)))
                if not pinned.any():
                    break
                free &= ~pinned
            q[self.dofs] = np.clip(qd + dq, lo, hi)
        return q


class ServoMap:
    """Turn joint-position targets into normalized actions for affine servos.

    ``force = gain * ctrl + bias1 * q`` at each actuator (``bias1 < 0``).  The
    static control that holds ``q_des`` against gravity is
    ``ctrl = (-bias1 * q_des + g(q)) / gain``; ``kp`` adds extra stiffness.
    """

    def __init__(self, model, act_ids, joint_ids):
        self.act_ids = np.asarray(act_ids, int)
        self.joint_ids = np.asarray(joint_ids, int)
        self.gain = model.actuator_gainprm[self.act_ids, 0].copy()
        self.k = -model.actuator_biasprm[self.act_ids, 1].copy()
        self.dof = model.jnt_dofadr[self.joint_ids]
        self.qadr = model.jnt_qposadr[self.joint_ids]

    def ctrl(self, data, q_des, kp=0.0, kd=0.0, extra=None):
        q = data.qpos[self.qadr]
        qd = data.qvel[self.dof]
        grav = data.qfrc_bias[self.dof]
        f = self.k * q_des + grav + kp * (q_des - q) - kd * qd
        if extra is not None:
            f = f + extra
        return f / self.gain


def ctrl_to_action(model, ctrl: np.ndarray) -> np.ndarray:
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    mean, rng = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return np.clip((ctrl - mean) / rng, -1.0, 1.0).astype(np.float32)


def smooth_toward(cur: np.ndarray, goal: np.ndarray, max_step: float, alpha: float = 1.0) -> np.ndarray:
    """Move ``cur`` toward ``goal``: a first-order filter with a speed cap."""
    delta = alpha * (goal - cur)
    n = float(np.linalg.norm(delta))
    if n > max_step:
        delta *= max_step / n
    return cur + delta


# Hand joints counted from the first finger joint (the same layout in every Adroit task):
# first, middle, ring finger (4 each: J3 abduction, J2 MCP, J1 PIP, J0 DIP), little finger
# (5: metacarpal first) and thumb (5).
_HAND_FF, _HAND_MF, _HAND_RF = (0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11)
_HAND_LF, _HAND_TH = (12, 13, 14, 15, 16), (17, 18, 19, 20, 21)


def hand_shape(fingers, thumb) -> np.ndarray:
    """Finger joint targets ``(22,)`` for an ``(MCP, PIP, DIP)`` finger shape and five thumb
    angles; abduction and the little finger's metacarpal stay at 0."""
    h = np.zeros(22)
    mcp, pip, dip = fingers
    for f in (_HAND_FF, _HAND_MF, _HAND_RF):
        h[f[1]], h[f[2]], h[f[3]] = mcp, pip, dip
    h[_HAND_LF[2]], h[_HAND_LF[3]], h[_HAND_LF[4]] = mcp, pip, dip
    h[_HAND_TH[0]:_HAND_TH[4] + 1] = thumb
    return h


class BentApproach:
    """Mixin before an observed expert: a side (+1 / -1) drawn from ``seed`` each time a
    phase in ``PHASES`` starts, recorded in ``sides`` as ``(SEGMENT, side)``; while in those
    phases the action is the subclass's ``_bent(obs)``.  ``MM_PARAMS`` are the bend's own
    params, split from the expert's."""

    MM_PARAMS: dict = {}
    SEGMENT = "approach"
    PHASES: tuple = ()

    def __init__(self, env, params: dict | None = None, seed: int | None = None):
        params = dict(params or {})
        mm = {k: params.pop(k) for k in list(params) if k in self.MM_PARAMS}
        super().__init__(env, params)
        self.mm = {**self.MM_PARAMS, **mm}
        self.rng = np.random.default_rng(seed)
        self.sides: list[tuple[str, int]] = []
        self._approaching = False

    def reset(self, obs):
        self.sides, self._approaching = [], False

    def _plan(self, obs):
        out = super()._plan(obs)
        approaching = out[1] in self.PHASES
        if approaching and not self._approaching:
            self.sides.append((self.SEGMENT, 1 if self.rng.random() < 0.5 else -1))
        self._approaching = approaching
        if not approaching:
            return out
        return self._bent(obs), out[1]
