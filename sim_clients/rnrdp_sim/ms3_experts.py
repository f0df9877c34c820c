"""Scripted experts for the ManiSkill3 dynamic tasks, acting on the state observation only.

``RollBall-v1`` (``pd_ee_delta_pos``, obs 44): the policy's observation holds the
finger joints (``qpos[7:9]``), the TCP pose, the goal, the ball's pose and velocity, so
each action here is a function of that vector alone (no timers, no env internals):

* over the ball at a safe height (the fingertips clear its top), then down around it
  with the gripper open once the fingers straddle it (the fingers open along world x);
* close on it, carry it along the ball-to-goal line, and open the gripper once it moves
  along that line faster than ``VREL``: it rolls on with the hand's velocity, whose
  direction the delta-position controller follows closely (a strike with the closed
  fingers does not: their flat face sends the ball along world -y whatever the aim);
* then hold still while it rolls.

The table's frame: the robot stands at (-0.1, 1.0) facing -y, so a root-frame delta
(dx, dy) moves the TCP by (dy, -dx) in the world (:func:`_world_to_root`).
"""

from __future__ import annotations

import numpy as np

from rnrdp_sim.expert_rollout import run_episode  # noqa: F401 - the experts' episode runner

# RollBall-v1 state observation (mani_skill/envs/tasks/tabletop/roll_ball.py, _get_obs_extra)
QPOS, TCP_P, GOAL_P, BALL_P, BALL_V = slice(0, 9), slice(18, 21), slice(25, 28), slice(28, 31), slice(35, 38)


def _world_to_root(d: np.ndarray) -> np.ndarray:
    """World xyz displacement -> RollBall's panda root frame (rotated -90 degrees about z)."""
    return np.array([-d[1], d[0], d[2]])


class RollBallExpert:
    """Grasp, carry and release the ball towards the goal (actions: dx, dy, dz, gripper)."""

    STEP_M = 0.1  # the controller's metres per unit action
    GAIN = 3.0
    ZT, ZH, ZC = 0.11, 0.10, 0.038  # TCP heights: travel, hover over the ball, grasp
    VREL = 0.6  # m/s along the line at which the ball is let go
    LAT = 0.015  # m/s of sideways ball velocity tolerated at release
    YMIN = 0.36  # let go by here at the latest (the arm's reach ends near y = 0.27)
    OPEN, CLOSE = 1.0, -1.0
    FULL_OPEN = 0.078  # finger gap (m) taken as open
    LIFT = 0.05  # m the hand rises per step while the fingers open
    BALL_R = 0.035

    def __init__(self, env=None):
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        a, _ = self.act_phase(obs)
        return a

    def act_phase(self, obs: np.ndarray) -> tuple[np.ndarray, str]:
        o = np.asarray(obs, np.float64).reshape(-1)
        q, t, g, b, v = o[QPOS], o[TCP_P], o[GOAL_P], o[BALL_P], o[BALL_V]
        u = (g - b)[:2]
        u = u / max(np.linalg.norm(u), 1e-9)
        fingers = q[7] + q[8]  # 0.08 open, about 0.064 closed on the ball
        rel = b - t
        dxy = float(np.linalg.norm(rel[:2]))
        held = fingers < 0.074 and dxy < 0.015 and abs(rel[2]) < 0.02
        along = float(v[:2] @ u)
        sideways = abs(v[0] * u[1] - v[1] * u[0])
        grip = self.OPEN
        if fingers > 0.072 and np.linalg.norm(v[:2]) > 0.3:
            # let go: keep pace with the ball, centred on it and rising, until the fingers
            # are wide open (a finger braking early drags it off its line), then hold still
            if fingers < self.FULL_OPEN and dxy < 0.03:
                tgt, phase = np.array([*(b[:2] + u * 0.1), t[2] + self.LIFT]), "open"
            else:
                tgt, phase = t.copy(), "roll"
        elif held and ((along > self.VREL and sideways < self.LAT) or b[1] < self.YMIN):
            tgt, phase = np.array([*(t[:2] + u * 0.1), self.ZC]), "release"
        elif held and fingers < 0.0715:
            tgt, phase, grip = np.array([*(t[:2] + u * 0.1), self.ZC]), "carry", self.CLOSE
        elif dxy < 0.006 and t[2] < self.ZC + 0.008:
            tgt, phase, grip = np.array([*b[:2], self.ZC]), "grasp", self.CLOSE
        elif dxy < 0.03:
            # down only while the open fingers straddle the ball (they open along world x)
            aligned = abs(rel[0]) < 0.005 and abs(rel[1]) < 0.01
            near = abs(rel[0]) < 0.01 and abs(rel[1]) < 0.02
            z = self.ZC if aligned else (t[2] if near and t[2] < self.ZH else self.ZH)
            tgt, phase = np.array([*b[:2], z]), "descend"
        else:
            # rise first when low, so the fingers pass over the ball
            tgt, phase = np.array([*(b[:2] if t[2] > self.ZT - 0.03 else t[:2]), self.ZT]), "approach"
        act = _world_to_root(tgt - t) / self.STEP_M * self.GAIN
        act = act / max(1.0, float(np.abs(act).max()))  # scale, not clip: keeps the direction
        act[2] = max(act[2], -0.6)
        return np.hstack([act, grip]).astype(np.float32), phase


# ---------------------------------------------------------------------------- PushT-v1

# PushT-v1 state observation (mani_skill/envs/tasks/tabletop/push_t.py, _get_obs_extra):
# qpos 0:7, qvel 7:14, TCP pose 14:21, goal position 21:24, T pose 24:31 (p, then q as wxyz)
PT_TCP, PT_GOAL, PT_TEE_P, PT_TEE_Q = slice(14, 17), slice(21, 24), slice(24, 27), slice(27, 31)
PT_GOAL_YAW = 5.0 / 3.0 * np.pi  # the env's fixed goal rotation (goal_z_rot); only its position is observed

# The T in its own frame as two boxes (centre x, centre y, half x, half y): the cross bar at
# negative y, the stem towards positive y; its centre of mass sits at about (0, 0.005).
_TEE_BOXES = np.array([[0.0, -0.0375, 0.1, 0.025], [0.0, 0.0625, 0.025, 0.075]])
_TEE_COM = np.array([0.0, 0.0054])


def _yaw(q: np.ndarray) -> float:
    """Rotation about z of a wxyz quaternion that only turns about z."""
    return 2.0 * float(np.arctan2(q[3], q[0]))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _rot2(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def _tee_distance(pts: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points in the T's frame to the T's outline (< 0 inside)."""
    pts = np.atleast_2d(pts)
    out = []
    for cx, cy, hx, hy in _TEE_BOXES:
        q = np.abs(pts - (cx, cy)) - (hx, hy)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        out.append(outside + np.minimum(q.max(axis=1), 0.0))
    return np.min(out, axis=0)


def _tee_contacts(spacing: float, clearance: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the T's outline (its frame) and their outward normals, every ``spacing`` m,
    kept where a stick ``clearance`` m out along the normal is clear of the whole T (not in
    the corner between the bar and the stem)."""
    pts, normals = [], []
    for cx, cy, hx, hy in _TEE_BOXES:
        for n in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = np.array(n, float)
            half = hy if n[0] else hx  # half length of this edge
            k = max(int(2 * half / spacing), 1)
            along = np.linspace(-half + 0.004, half - 0.004, k + 1)
            tangent = np.array([-n[1], n[0]])
            for s in along:
                p = np.array([cx, cy]) + n * (hx if n[0] else hy) + tangent * s
                if _tee_distance(p + n * 1e-3)[0] > 0 and _tee_distance(p + n * clearance)[0] > clearance - 1e-3:
                    pts.append(p)
                    normals.append(n)
    return np.array(pts), np.array(normals)


class PushTExpert:
    """Push the T with the stick tip onto its goal pose (actions: dx, dy, dz, drx, dry, drz).

    Each step it scores every contact on the T's outline by how well a push along the
    inward normal there moves the T towards the goal (translation and turn together), less
    the way the tip has to travel there; then it pushes if the tip is at that contact, else
    goes to a point just outside it, over the T when the way at table height is blocked."""

    M_PER_ACTION = 0.04  # the tip moves about this far per control step per unit action
    GAIN = 0.6  # fraction of the way to a waypoint asked for per step (the arm carries on ~25%)
    R_STICK = 0.008  # the stick's radius
    GAP = 0.012  # pre-contact stand-off from the T's edge (beyond the stick's radius)
    Z_PUSH = 0.02  # tip height while pushing (the T is 0.04 thick)
    Z_OVER = 0.065  # tip height that clears the T's top (0.041)
    C_LS = 0.067  # the T's limit-surface radius: its mean distance from the centre of mass
    RHO = 0.07  # metres of pose error one radian of turn error counts as
    TRAVEL_COST = 0.8  # score lost per metre the tip travels to a contact
    V_MAX, V_MIN, V_GAIN = 0.03, 0.004, 0.3  # push step (m) per control step

    def __init__(self, env=None):
        self.env = env
        self.c_pts, self.c_normals = _tee_contacts(0.01, self.R_STICK + self.GAP)

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        a, _ = self.act_phase(obs)
        return a

    # -- the plan: which contact to push at

    def _error(self, o: np.ndarray) -> np.ndarray:
        """Goal minus T pose: (dx, dy, RHO * dyaw)."""
        ep = (o[PT_GOAL] - o[PT_TEE_P])[:2]
        eth = _wrap(PT_GOAL_YAW - _yaw(o[PT_TEE_Q]))
        return np.array([ep[0], ep[1], self.RHO * eth])

    def _best_contact(self, o: np.ndarray, err: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """World contact point, outward normal and score of the best push."""
        tee_xy, th = o[PT_TEE_P][:2], _yaw(o[PT_TEE_Q])
        rot = _rot2(th)
        pts = (self.c_pts - _TEE_COM) @ rot.T  # contact points about the centre of mass
        normals = self.c_normals @ rot.T
        d = -normals  # push direction
        torque = pts[:, 0] * d[:, 1] - pts[:, 1] * d[:, 0]
        # quasi-static push with an ellipsoidal limit surface: twist ~ (force, torque / c^2)
        twist = np.column_stack([d, self.RHO * torque / self.C_LS**2])
        cos = twist @ err / (np.linalg.norm(twist, axis=1) * max(np.linalg.norm(err), 1e-9))
        world = tee_xy + rot @ _TEE_COM + pts
        pre = world + normals * (self.R_STICK + self.GAP)
        score = cos - self.TRAVEL_COST * np.linalg.norm(pre - o[PT_TCP][:2], axis=1)
        i = int(np.argmax(score))
        return world[i], normals[i], float(score[i])

    def _blocked(self, o: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the stick at table height would hit the T going straight from a to b."""
        tee_xy, th = o[PT_TEE_P][:2], _yaw(o[PT_TEE_Q])
        seg = a + np.linspace(0.0, 1.0, 12)[:, None] * (b - a)
        local = (seg - tee_xy) @ _rot2(th)  # world -> T frame (row vectors times R)
        return bool(np.any(_tee_distance(local) < self.R_STICK - 0.002))

    # -- the action

    def act_phase(self, obs: np.ndarray) -> tuple[np.ndarray, str]:
        o = np.asarray(obs, np.float64).reshape(-1)
        t = o[PT_TCP]
        err = self._error(o)
        p, n, _ = self._best_contact(o, err)
        perp = np.array([-n[1], n[0]])
        rel = t[:2] - p
        along, lat = float(rel @ n), float(rel @ perp)
        pre = p + n * (self.R_STICK + self.GAP)
        if t[2] < self.Z_PUSH + 0.012 and abs(lat) < 0.006 and -0.003 < along < self.R_STICK + self.GAP + 0.01:
            # at the contact: push along the inward normal, slower as the error shrinks
            step = float(np.clip(self.V_GAIN * np.linalg.norm(err), self.V_MIN, self.V_MAX))
            xy, phase = t[:2] - n * step - perp * lat, "push"
            delta = np.array([*(xy - t[:2]), self.GAIN * (self.Z_PUSH - t[2])])
            return self._action(delta), phase
        if np.linalg.norm(rel - n * (self.R_STICK + self.GAP)) < 0.01 or (
                t[2] < self.Z_OVER - 0.02 and not self._blocked(o, t[:2], pre)):
            tgt, phase = np.array([*pre, self.Z_PUSH]), "approach"
        elif t[2] < self.Z_OVER - 0.01:
            tgt, phase = np.array([*t[:2], self.Z_OVER + 0.01]), "lift"
        else:
            tgt, phase = np.array([*pre, self.Z_OVER + 0.01]), "over"
        return self._action(self.GAIN * (tgt - t)), phase

    def _action(self, delta: np.ndarray) -> np.ndarray:
        """The action that moves the tip by ``delta`` (m) this step, as far as |a| <= 1 allows."""
        act = delta / self.M_PER_ACTION
        act = act / max(1.0, float(np.abs(act).max()))  # scale, not clip: keeps the direction
        act[2] = np.clip(act[2], -0.6, 0.6)  # fast vertical moves throw the tip sideways
        return np.hstack([act, np.zeros(3)]).astype(np.float32)


_EXPERTS = {"RollBall-v1": RollBallExpert, "PushT-v1": PushTExpert}


def expert_for(env_id: str, env=None):
    """The scripted expert for a ManiSkill3 env id."""
    try:
        return _EXPERTS[env_id](env)
    except KeyError:
        raise ValueError(f"no scripted expert for {env_id!r}; there are: {', '.join(_EXPERTS)}") from None
