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

``PushT-v1`` (``pd_ee_delta_pose``, obs 31, action 6: panda_stick has no gripper): the
observation holds the stick tip's pose, the goal's position and the T's pose (the goal's
rotation is the env's constant ``5/3 pi``).  Each step :class:`PushTExpert` scores pushes
at points around the T's outline, straight in or slanted, with a quasi-static model (an
ellipsoidal limit surface, a sticking contact), keeps the one whose motion of the T points
best at the goal pose less the cost of getting there, and either pushes (hard enough not
to stall: the arm is soft and the T's friction high) or moves the tip to just outside that
contact, over the T when the way at table height is blocked.  It also turns the stick back
upright every step, since pushes twist the hand.  Here the robot's root frame is the
world's, shifted: no axis swap.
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
PT_TCP, PT_TCP_Q, PT_GOAL, PT_TEE_P, PT_TEE_Q = slice(14, 17), slice(17, 21), slice(21, 24), slice(24, 27), slice(27, 31)
PT_STICK_DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # TCP orientation with the stick vertical (wxyz)
PT_GOAL_YAW = 5.0 / 3.0 * np.pi  # the env's fixed goal rotation (goal_z_rot); only its position is observed

# The T in its own frame as two boxes (centre x, centre y, half x, half y): the cross bar at
# negative y, the stem towards positive y; its centre of mass sits at about (0, 0.005).
_TEE_BOXES = np.array([[0.0, -0.0375, 0.1, 0.025], [0.0, 0.0625, 0.025, 0.075]])
_TEE_COM = np.array([0.0, 0.0054])


def _yaw(q: np.ndarray) -> float:
    """Rotation about z of a wxyz quaternion that only turns about z."""
    return 2.0 * float(np.arctan2(q[3], q[0]))


def _wrap(a: float) -> float:
    """An angle in [-pi, pi)."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _rot2(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _rotation_to(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) of the rotation that takes orientation q_from to q_to."""
    e = _quat_mul(q_to, q_from * np.array([1.0, -1.0, -1.0, -1.0]))
    if e[0] < 0:
        e = -e  # the short way round
    s = float(np.linalg.norm(e[1:]))
    return np.zeros(3) if s < 1e-9 else e[1:] / s * 2.0 * np.arctan2(s, e[0])


def _tee_distance(pts: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points in the T's frame to the T's outline (< 0 inside)."""
    pts = np.atleast_2d(pts)
    out = []
    for cx, cy, hx, hy in _TEE_BOXES:
        q = np.abs(pts - (cx, cy)) - (hx, hy)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        out.append(outside + np.minimum(q.max(axis=1), 0.0))
    return np.min(out, axis=0)


def _tee_outward(pts: np.ndarray) -> np.ndarray:
    """Unit directions (T's frame) in which the distance to the T grows fastest at pts."""
    eps = 1e-4
    grad = np.column_stack([_tee_distance(pts + d) - _tee_distance(pts - d) for d in np.eye(2) * eps])
    return grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)


def _tee_contacts(spacing: float, clearance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact points on the T's outline every ``spacing`` m (T's frame), their outward
    normals, and how much edge lies beyond each point on either side (along n turned +90
    degrees, then the other way).  Points are kept only where a stick ``clearance`` m out
    along the normal is clear of the whole T (so none deep in the bar-stem corners)."""
    pts, normals, room = [], [], []
    for cx, cy, hx, hy in _TEE_BOXES:
        for n in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = np.array(n, float)
            half = hy if n[0] else hx  # half length of this edge
            k = max(int(2 * half / spacing), 1)
            tangent = np.array([-n[1], n[0]])
            for s in np.linspace(-half + 0.004, half - 0.004, k + 1):
                p = np.array([cx, cy]) + n * (hx if n[0] else hy) + tangent * s
                if _tee_distance(p + n * 1e-3)[0] > 0 and _tee_distance(p + n * clearance)[0] > clearance - 1e-3:
                    pts.append(p)
                    normals.append(n)
                    room.append((half - s, half + s))
    return np.array(pts), np.array(normals), np.array(room)


class PushTExpert:
    """Push the T with the stick tip onto its goal pose (actions: dx, dy, dz, drx, dry, drz).

    Each step it scores pushes at every contact on the T's outline, straight in or slanted
    (:meth:`_plan`), by how well the T's resulting motion points at the goal pose, less what
    it costs to get the tip there; then it pushes if the tip is at that contact, else goes to
    a point just outside it, over the T when the way at table height is blocked."""

    M_PER_ACTION = 0.04  # the tip moves about this far per control step per unit action
    RAD_PER_ACTION, ROT_GAIN = 0.1, 1.0  # the controller's radians per unit rotation action
    GAIN = 0.6  # fraction of the way to a waypoint asked for per step (the arm carries on ~25%)
    R_STICK = 0.008  # the stick's radius
    GAP = 0.012  # pre-contact stand-off from the T's edge (beyond the stick's radius)
    Z_PUSH = 0.02  # tip height while pushing (the T is 0.04 thick)
    Z_CLEAR = 0.052  # above this the tip clears the T's top (0.041)
    Z_OVER = 0.065  # tip height when flying over the T
    C_LS = 0.067  # the T's limit-surface radius: its mean distance from the centre of mass
    MU = 1.0  # stick-T friction assumed by the plan (the sim's is about 1.65)
    SLANTS = np.deg2rad([-50.0, -25.0, 0.0, 25.0, 50.0])  # push directions off the inward normal
    BACK_TRIGGER, BACK_TO = 0.003, 0.012  # closer than this to the T, step back to that gap before rising
    LAT_TOL = 0.01  # how far off its push line the tip may be and still push
    ROOM = 0.02  # edge a slanted push needs ahead of its contact
    RHO = 0.07  # metres of pose error one radian of turn error counts as
    TRAVEL_COST = 0.8  # score lost per metre the tip travels to a contact
    RECONTACT_COST = 0.1  # score lost by leaving the contact the tip is at
    LIFT_COST = 0.1  # score lost by a contact only reached over the T
    # push strength, as |action|: the arm is soft (about 250 N/m between the commanded and the
    # actual tip), and the T's friction with the table (mu about 1.65) wants some 13 N, so a
    # weak push just stalls; it grows with the pose error
    A_STALL, A_GAIN = 0.9, 3.0

    def __init__(self, env=None):
        self.env = env
        pts, normals, room = _tee_contacts(0.01, self.R_STICK + self.GAP)
        # every (contact, slant) pair, in the T's frame about its centre of mass
        k = len(self.SLANTS)
        r = np.repeat(pts - _TEE_COM, k, axis=0)
        n = np.repeat(normals, k, axis=0)
        slant = np.tile(self.SLANTS, len(pts))
        c, s = np.cos(slant), np.sin(slant)
        u = np.column_stack([-c * n[:, 0] + s * n[:, 1], -s * n[:, 0] - c * n[:, 1]])  # -n turned by slant
        # the tip starts GAP back along its push line, which has to be clear of the T, and a
        # slanted push must have edge left ahead of it (the tip slides along it at first)
        pre = r + n * self.R_STICK - u * self.GAP
        ahead = np.where(slant > 0, np.repeat(room[:, 1], k), np.repeat(room[:, 0], k))
        keep = (_tee_distance(pre + _TEE_COM) > self.R_STICK + 0.003) & ((slant == 0) | (ahead > self.ROOM))
        self.r, self.n, self.u, self.pre = r[keep], n[keep], u[keep], pre[keep]
        self.twist, self.load = self._push_twists()

    def _push_twists(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit twists (vx, vy, RHO * w) of the T, its frame, under each push; and the fraction
        of the full sliding friction the push has to overcome.

        Quasi-static pushing with an ellipsoidal limit surface of radius C_LS: a contact force
        f gives the twist (f, (k . f) / c^2), k = z x r; the contact point then moves with
        (I + k k^T / c^2) f, which must be the tip's motion u while the contact sticks, and f
        stays in the friction cone (clamped to its edge when the contact slides)."""
        c2 = self.C_LS**2
        k = np.column_stack([-self.r[:, 1], self.r[:, 0]])
        f = np.empty_like(self.u)
        for i in range(len(self.u)):
            f[i] = np.linalg.solve(np.eye(2) + np.outer(k[i], k[i]) / c2, self.u[i])
        # clamp the force into the friction cone around the inward normal
        inward = -self.n
        ang = np.arctan2(inward[:, 0] * f[:, 1] - inward[:, 1] * f[:, 0], np.sum(inward * f, axis=1))
        ang = np.clip(ang, -np.arctan(self.MU), np.arctan(self.MU))
        f = np.column_stack([np.cos(ang) * inward[:, 0] - np.sin(ang) * inward[:, 1],
                             np.sin(ang) * inward[:, 0] + np.cos(ang) * inward[:, 1]])
        torque = np.sum(k * f, axis=1)
        twist = np.column_stack([f, self.RHO * torque / c2])
        twist /= np.linalg.norm(twist, axis=1, keepdims=True)
        load = 1.0 / np.sqrt(1.0 + (torque / self.C_LS) ** 2)
        return twist, load

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        a, _ = self.act_phase(obs)
        return a

    # -- the plan: where and which way to push

    def _error(self, o: np.ndarray) -> np.ndarray:
        """Goal minus T pose in the world: (dx, dy, RHO * dyaw)."""
        ep = (o[PT_GOAL] - o[PT_TEE_P])[:2]
        eth = _wrap(PT_GOAL_YAW - _yaw(o[PT_TEE_Q]))
        return np.array([ep[0], ep[1], self.RHO * eth])

    def _blocked(self, tip: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Whether the stick at table height would hit the T going straight from tip to
        each of goals (all in the T's frame about its centre of mass)."""
        f = np.linspace(0.0, 1.0, 10)[None, :, None]
        seg = tip + f * (goals[:, None, :] - tip)
        d = _tee_distance(seg.reshape(-1, 2) + _TEE_COM).reshape(len(goals), -1)
        return np.any(d < self.R_STICK - 0.002, axis=1)

    @staticmethod
    def _tee_frame(o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The T's rotation (T frame -> world) and its centre of mass in the world."""
        rot = _rot2(_yaw(o[PT_TEE_Q]))
        return rot, o[PT_TEE_P][:2] + rot @ _TEE_COM

    def _plan(self, o: np.ndarray, err: np.ndarray) -> int:
        """Index of the best (contact, slant) push for the current observation: the one
        whose motion of the T points best at the goal pose, less the cost of getting there
        (the way to go, leaving the contact the tip is at, having to go over the T)."""
        rot, com = self._tee_frame(o)
        tip = (o[PT_TCP][:2] - com) @ rot  # the tip in the T's frame
        e = np.array([*(rot.T @ err[:2]), err[2]])
        cos = self.twist @ e / max(np.linalg.norm(e), 1e-9)
        low = o[PT_TCP][2] < self.Z_CLEAR
        touching = low & (np.linalg.norm(tip - (self.r + self.n * self.R_STICK), axis=1) < 0.012)
        over = self._blocked(tip, self.pre) if low else np.zeros(len(self.pre), bool)
        score = (cos - self.TRAVEL_COST * np.linalg.norm(self.pre - tip, axis=1)
                 - self.RECONTACT_COST * ~touching - self.LIFT_COST * over)
        return int(np.argmax(score))

    # -- the action

    def act_phase(self, obs: np.ndarray) -> tuple[np.ndarray, str]:
        """The action and the name of what it does (push, approach, lift, back off, over,
        descend), from the observation alone."""
        o = np.asarray(obs, np.float64).reshape(-1)
        t = o[PT_TCP]
        err = self._error(o)
        i = self._plan(o, err)
        rot, com = self._tee_frame(o)
        # to the world: where the tip's centre touches, the push direction, the start point
        p, u = com + rot @ (self.r[i] + self.n[i] * self.R_STICK), rot @ self.u[i]
        pre = com + rot @ self.pre[i]
        rel = t[:2] - p
        side = np.array([-u[1], u[0]])
        along, lat = float(rel @ u), float(rel @ side)
        if t[2] < self.Z_PUSH + 0.012 and abs(lat) < self.LAT_TOL and -self.GAP - 0.01 < along < 0.006:
            # at the contact: push, hard enough not to stall, harder while far from the goal,
            # steering back onto the push line; the arm sags under load, so hold the height
            strength = float(min(self.A_STALL * self.load[i] + self.A_GAIN * np.linalg.norm(err), 1.0))
            push = u - side * lat / self.LAT_TOL
            xy = push / np.linalg.norm(push) * strength * self.M_PER_ACTION
            return self._action(np.array([*xy, self.Z_PUSH - t[2]]), o), "push"
        tgt, phase = self._waypoint(o, pre)
        return self._action(self.GAIN * (tgt - t), o), phase

    def _waypoint(self, o: np.ndarray, pre: np.ndarray) -> tuple[np.ndarray, str]:
        """Where the tip heads for next on its way to the pre-contact point ``pre`` (world)."""
        t = o[PT_TCP]
        rot, com = self._tee_frame(o)
        tip = (t[:2] - com) @ rot  # T's frame, about the centre of mass
        if t[2] > self.Z_CLEAR:
            # above the T: fly over to the pre-contact point, then down onto it
            near = np.linalg.norm(t[:2] - pre) < 0.015
            return (np.array([*pre, self.Z_PUSH]), "descend") if near else (np.array([*pre, self.Z_OVER]), "over")
        if not self._blocked(tip, ((pre - com) @ rot)[None])[0]:
            return np.array([*pre, self.Z_PUSH]), "approach"
        # the way is blocked: rise, moving off the T to a gap of BACK_TO meanwhile
        local = tip + _TEE_COM
        gap = float(_tee_distance(local)[0]) - self.R_STICK
        away = rot @ _tee_outward(local)[0] * max(self.BACK_TO - gap, 0.0)
        if gap < self.BACK_TRIGGER and (gap > -self.R_STICK or t[2] < self.Z_PUSH + 0.01):
            # touching its side: step back first, as rising against it (high friction) tips
            # the T up onto the stick, which then carries it away
            return np.array([*(t[:2] + away), t[2]]), "back off"
        return np.array([*(t[:2] + away), self.Z_OVER]), "lift"

    def _action(self, delta: np.ndarray, o: np.ndarray) -> np.ndarray:
        """The action that moves the tip by ``delta`` (m) this step, as far as |a| <= 1 allows,
        turning the stick back upright: pushes twist the hand, a zero rotation command holds
        whatever orientation it has, and a tilted stick pushes badly (it stalls)."""
        act = delta / self.M_PER_ACTION
        act = act / max(1.0, float(np.abs(act).max()))  # scale, not clip: keeps the direction
        act[2] = np.clip(act[2], -0.6, 0.6)  # fast vertical moves throw the tip sideways
        # the controller turns the hand by minus the commanded world-frame rotation vector
        rot = np.clip(-_rotation_to(o[PT_TCP_Q], PT_STICK_DOWN) / self.RAD_PER_ACTION * self.ROT_GAIN, -1.0, 1.0)
        return np.hstack([act, rot]).astype(np.float32)


_EXPERTS = {"RollBall-v1": RollBallExpert, "PushT-v1": PushTExpert}


def expert_for(env_id: str, env=None):
    """The scripted expert for a ManiSkill3 env id."""
    try:
        return _EXPERTS[env_id](env)
    except KeyError:
        raise ValueError(f"no scripted expert for {env_id!r}; there are: {', '.join(_EXPERTS)}") from None
