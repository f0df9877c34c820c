"""Scripted observation-driven expert for ``AdroitHandHammer-v1``.

The hammer lies on the table, handle along world x, striking face toward +y.  The
nail sticks out of a board, head toward -x, and slides into it along the board's
-z axis (about +x, turned 21 degrees toward +y), held by dry friction; success is
the nail in by more than 8.1 of its 9.1 cm.  The four arm joints
(ARRx, ARRy, WRJ1, WRJ0) turn the face only about 52 of the 69 degrees to the nail
axis, so the nail is driven by *pressing* the edge of the tilted face along the
axis, not by a swing.

``HammerObsExpert`` acts on the current 46-dim observation alone -- no timers, no
integrators, nothing kept between calls -- so a policy that sees the observation
can clone it (see ``docs/results/2026-12-14-learnable-demos.md``).  It reads

* ``obs[0:26]``: arm/wrist and finger joint angles (the model's qpos, used for the
  kinematics, the IK start and gravity compensation on a private model copy);
* ``obs[26]``: the nail's insertion (it ends the press);
* ``obs[33:36]``: the palm's grasp site ``S_grasp``;
* ``obs[36:39]``, ``obs[39:42]``: hammer position (handle centre) and Euler angles,
  from which the striking-face centre and normal follow;
* ``obs[42:45]``: the nail head.

The hammer velocities and the nail force (``obs[27:33]``, ``obs[45]``) are not used.
Each call picks its phase from what it sees:

* ``reach`` / ``close``: bring the grasp site over, then down to, a point 3.5 cm on
  the robot's side of the handle centre, turning the palm across the handle; the
  fingers close once it is there (a closing hand widens the tolerance, so it keeps
  closing);
* held (fingers mostly closed, the palm within 7 cm of the handle): ``lift`` the face
  off the table, ``align`` it 4 cm in front of the nail head while turning its normal
  toward the nail axis, then ``press``: aim 6 cm past the nail head along the axis.
  The press blends in as the face comes within 3 cm of the axis, and with it the
  turn and level terms relax (the wrist cannot square the face anyway, and fighting
  it during the press twists the hammer out of the hand).  The fingers aim past the
  closed shape, since their servos are weak;
* ``done``: the nail is in: the face backs off to 1 cm in front of the nail head and
  the hand stays turned as it pressed.  The grip slowly creeps open in that pose
  (the hammer falls 90-285 steps later on seeds 0-99); ``rest``: the hammer has gone
  and the nail is in: the arm stays and the hand opens.  Before the nail is in, a lost
  hammer is reached for again wherever it lies.

Commands are relative to the observed state: a capped Cartesian step of the face
(or grasp site) toward the phase's goal, damped least-squares IK from the observed
joint angles (a joint at its limit drops out so the others take over), a cap on the
joint step, gravity compensated at the observed pose, and finger targets the
observed angles plus a capped step.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
from gymnasium_robotics.utils.rotations import euler2mat

from .adroit_common import BentApproach, ServoMap, cap, ctrl_to_action, hand_shape, ramp, rot_err

ENV_ID = "AdroitHandHammer-v1"
MAX_STEPS = 400

ARM = [0, 1, 2, 3]  # ARRx, ARRy, WRJ1, WRJ0 (qpos, dof and actuator indices coincide)
HAND = slice(4, 26)
# In the hammer body frame the handle centre is the origin and the head a cylinder
# along z at x = -0.24 (radius 2 cm, 8 cm long); the striking face is its -z end.
FACE_LOCAL = np.array([-0.24, 0.0, -0.04])
FACE_NORMAL_LOCAL = np.array([0.0, 0.0, -1.0])
TABLE_FACE_Z = 0.035  # face-centre height of the hammer lying on the table

PARAMS = dict(
    gy=-0.035, gz=0.01,               # grasp-site goal relative to the handle centre (world)
    hover=0.06, hover_slope=2.0,      # reach: height over the grasp point, shrinking near it
    close_r=0.02, close_hold_r=0.05,  # close within this of the grasp point (wider once closing)
    hold_r=0.07, half_handle=0.05,    # closed fingers this near the handle segment: held
    g_hold=0.6,                       # closure fraction above which the hand holds
    lift_dz=0.03,                     # lift: the face this far over the table before it moves sideways
    standoff=0.04,                    # align: face centre this far in front of the nail head
    tol_lat=0.03, ramp_lat=0.01,      # press once the face is this near the nail axis
    depth=0.06,                       # press: aim this far past the nail head
    nail_in=(0.0805, 0.0815),         # nail insertion (m) over which the press gives way to holding
    backoff=0.01,                     # ... the face this far in front of the nail head
    step_reach=0.03, step_carry=0.03, step_press=0.1,  # Cartesian step caps (m)
    w_yaw=0.1, w_level=0.3, yaw_cap=0.15,  # IK weights of the face turn / palm level, error cap (rad)
    press_relax=0.85,                 # ... and how much of them the press gives up
    w_null=(0.02, 0.02, 0.01, 0.01),  # IK pull toward the zero posture
    dq_max=0.1,                       # cap on the joint target's distance from the observed angle
    f_pre=(0.1, 0.1, 0.1), f_close=(1.3, 1.2, 1.0),
    th_pre=(0.3, 0.6, 0.0, 0.0, 0.0), th_close=(0.5, 1.0, 0.0, 0.5, -0.5),
    squeeze=0.2,                      # held: finger targets this far (x closing motion) past the closed shape
    open_rate=0.1, close_rate=0.25, grip_rate=2.0,  # finger steps (rad): opening, closing, squeezing
    max_norm_step=0.3,                # ... at most this fraction of the finger control range
    kp_arm=(300.0, 300.0, 5.0, 5.0),
    ik_iters=6,
)


def _horizontal_unit(v):
    v = np.array([v[0], v[1], 0.0])
    return v / max(float(np.linalg.norm(v)), 1e-6)


class HammerObsExpert:
    """Hammer expert whose action is a function of the current 46-dim observation only.

    ``reset`` does nothing; ``phase(obs)`` names the phase ``act(obs)`` is in.
    """

    def __init__(self, env, params: dict | None = None):
        unknown = set(params or {}) - set(PARAMS)
        if unknown:
            raise KeyError(f"unknown HammerObsExpert params: {sorted(unknown)}")
        self.p = p = {**PARAMS, **(params or {})}
        m = copy.deepcopy(env.unwrapped.model)
        self.m, self.d = m, mujoco.MjData(m)
        self.palm_bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "palm")
        board = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "nail_board")
        mujoco.mj_kinematics(m, self.d)
        # the nail slides along the board's -z axis; a reset only moves the board in height
        self.u = -self.d.xmat[board].reshape(3, 3)[:, 2].copy()
        self.R0 = self.d.xmat[self.palm_bid].reshape(3, 3).copy()
        self.arm = ServoMap(m, ARM, ARM)
        self.hand = ServoMap(m, range(4, 26), range(4, 26))
        self.lo, self.hi = m.jnt_range[ARM, 0].copy(), m.jnt_range[ARM, 1].copy()
        self.pre = hand_shape(p["f_pre"], p["th_pre"])
        self.closed = hand_shape(p["f_close"], p["th_close"])
        lo, hi = m.actuator_ctrlrange[HAND, 0], m.actuator_ctrlrange[HAND, 1]
        # the finger servos are weak (1 Nm/rad): a held hammer is squeezed by aiming past the closed shape
        self.squeezed = np.clip(self.closed + p["squeeze"] * (self.closed - self.pre), lo, hi)
        self._flex = np.abs(self.closed - self.pre) > 0.2  # joints that do the closing
        self._hand_step_cap = p["max_norm_step"] * 0.5 * (hi - lo)
        self._open_step = np.minimum(p["open_rate"], self._hand_step_cap)
        self._jp = np.zeros((3, m.nv))
        self._jr = np.zeros((3, m.nv))
        self._bias = np.zeros(m.nv)

    def reset(self, obs):  # nothing to remember between steps
        pass

    def closure(self, q_hand) -> float:
        """How far the fingers are from the open toward the closed shape (0 .. 1.5)."""
        f = self._flex
        return float(np.clip(np.mean((q_hand[f] - self.pre[f]) / (self.closed - self.pre)[f]), 0.0, 1.5))

    def act(self, obs):
        return self._plan(obs)[0]

    def phase(self, obs) -> str:
        """The phase ``act`` picks for this observation (for inspection only)."""
        return self._plan(obs)[1]

    def _observe(self, obs):
        """qpos of the hand and arm (hammer and nail left at zero: only the hand's
        kinematics are needed), with the private model's kinematics and gravity."""
        m, d = self.m, self.d
        q = np.zeros(m.nq)
        q[:26] = obs[:26]
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)  # zero velocity: gravity only
        return q

    def _ik(self, q, point, goal, yaw_dir, yaw_to, w_yaw, w_level=0.0):
        """Arm joint targets moving a palm-fixed ``point`` to ``goal`` and turning the
        palm-fixed direction ``yaw_dir`` (horizontal at ``q``) about the vertical toward
        ``yaw_to``; ``w_level`` keeps the palm's pitch about world x at the zero pose's."""
        m, d, p = self.m, self.d, self.p
        Rp = d.xmat[self.palm_bid].reshape(3, 3)
        pt_local = Rp.T @ (point - d.xpos[self.palm_bid])
        yd_local = Rp.T @ yaw_dir
        w_null = np.asarray(p["w_null"], dtype=float)
        yaw_cap = p["yaw_cap"]
        qd = q.copy()
        for it in range(int(p["ik_iters"])):
            if it:
                d.qpos[:] = qd
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
            Rp = d.xmat[self.palm_bid].reshape(3, 3)
            pw = d.xpos[self.palm_bid] + Rp @ pt_local
            mujoco.mj_jac(m, d, self._jp, self._jr, pw, self.palm_bid)
            v = Rp @ yd_local
            e_yaw = np.arctan2(v[0] * yaw_to[1] - v[1] * yaw_to[0], v[0] * yaw_to[0] + v[1] * yaw_to[1])
            e_level = rot_err(Rp, self.R0)[0]
            qa = qd[ARM]
            J = np.vstack([self._jp[:, ARM], w_yaw * self._jr[2:3, ARM],
                           w_level * self._jr[0:1, ARM], np.diag(w_null)])
            e = np.concatenate([goal - pw, [w_yaw * np.clip(e_yaw, -yaw_cap, yaw_cap)],
                                [w_level * np.clip(e_level, -yaw_cap, yaw_cap)], -w_null * qa])
            # a joint at its limit and pushed outward drops out, so the others take
            # over (the wrist's WRJ1 runs into its limit during the press)
            free = np.ones(len(ARM), dtype=bool)
            dq = np.zeros(len(ARM))
            for _ in range(3):
                Jf = J[:, free]
                dq[:] = 0.0
                dq[free] = np.linalg.solve(Jf.T @ Jf + 1e-4 * np.eye(int(free.sum())), Jf.T @ e)
                pinned = free & (((qa <= self.lo + 1e-6) & (dq < 0)) | ((qa >= self.hi - 1e-6) & (dq > 0)))
                if not pinned.any():
                    break
                free &= ~pinned
            qd[ARM] = np.clip(qa + dq, self.lo, self.hi)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        return qd

    def _plan(self, obs):
        obs = np.asarray(obs, dtype=float)
        p, u = self.p, self.u
        q = self._observe(obs)
        palm, hp, nail = obs[33:36], obs[36:39], obs[42:45]
        Rh = euler2mat(obs[39:42])
        face, n_face, axis = hp + Rh @ FACE_LOCAL, Rh @ FACE_NORMAL_LOCAL, Rh[:, 0]
        grasp_pt = hp + np.array([0.0, p["gy"], p["gz"]])
        err = grasp_pt - palm
        dist, dxy = float(np.linalg.norm(err)), float(np.linalg.norm(err[:2]))
        s_h = float(np.clip((palm - hp) @ axis, -p["half_handle"], p["half_handle"]))
        d_handle = float(np.linalg.norm(palm - (hp + s_h * axis)))
        c = self.closure(q[HAND])
        # closing fingers move at a capped rate; once they are round the handle the
        # target jumps to the squeezed shape, whose force is what holds the hammer
        w = ramp(c, 0.4, 0.7)
        grip = (1.0 - w) * np.minimum(p["close_rate"], self._hand_step_cap) + w * p["grip_rate"]
        # a nail that is in stops the press (pushing on it would only lever the hammer out)
        done = ramp(float(obs[26]), *p["nail_in"])
        if c > p["g_hold"] and d_handle < p["hold_r"]:
            rel = face - nail
            lat = rel - float(rel @ u) * u
            s = ramp(p["tol_lat"] - float(np.linalg.norm(lat)), 0.0, p["ramp_lat"])
            goal = nail + u * ((1 - s) * -p["standoff"] + s * p["depth"])
            goal = (1 - done) * goal + done * (nail - p["backoff"] * u)
            lift = ramp(face[2] - TABLE_FACE_Z, 0.0, p["lift_dz"])
            if lift < 1.0:  # up first: the head would drag on the table
                goal = face + lift * cap(goal - face, 1.0) + np.array([0.0, 0.0, 0.03])
            step = p["step_carry"] + s * (p["step_press"] - p["step_carry"])
            # once the nail is in the hand stays turned as it pressed: turning back loosens the grip
            relax = 1.0 - max(s, done) * p["press_relax"]
            q_ik = self._ik(q, face, face + cap(goal - face, step), _horizontal_unit(n_face), u,
                            w_yaw=p["w_yaw"] * relax, w_level=p["w_level"] * relax)
            hand_goal, hstep = self.squeezed, grip
            if done >= 0.5:
                phase = "done"
            else:
                phase = "press" if s >= 0.5 else ("lift" if lift < 1.0 else "align")
        elif done >= 0.5:
            # the nail is in and the hammer has slipped from the hand: stay, open the hand
            q_ik, hand_goal, hstep, phase = q, self.pre, self._open_step, "rest"
        else:
            if dist < p["close_r"] or (c > 0.25 and dist < p["close_hold_r"]):
                goal, hand_goal, hstep, phase = grasp_pt, self.closed, grip, "close"
            else:
                # hover over the grasp point, coming down as the palm gets over it
                # (and staying down while the fingers are still closed round the handle)
                hover = min(p["hover"], max(p["hover_slope"] * max(dxy - 0.01, 0.0), p["hover"] * min(1.0, 2.0 * c)))
                goal = grasp_pt + np.array([0.0, 0.0, hover])
                hand_goal, hstep, phase = self.pre, self._open_step, "reach"
            # the palm's -x axis (across the fingers) turns toward the handle axis
            px = -self.d.xmat[self.palm_bid].reshape(3, 3)[:, 0]
            q_ik = self._ik(q, palm, palm + cap(goal - palm, p["step_reach"]), _horizontal_unit(px),
                            _horizontal_unit(axis), w_yaw=p["w_yaw"])
        q_des = q[ARM] + np.clip(q_ik[ARM] - q[ARM], -p["dq_max"], p["dq_max"])
        hand_des = q[HAND] + np.clip(hand_goal - q[HAND], -hstep, hstep)
        ctrl = np.zeros(self.m.nu)
        kp = np.asarray(p["kp_arm"])
        ctrl[ARM] = (self.arm.k * q_des + self._bias[ARM] + kp * (q_des - q[ARM])) / self.arm.gain
        ctrl[HAND] = (self.hand.k * hand_des + self._bias[HAND]) / self.hand.gain
        return ctrl_to_action(self.m, ctrl), phase


MULTIMODAL_PARAMS = dict(
    reach_arc=0.10,   # sideways offset (along the handle) of the reach at reach_span or more from its waypoint, m
    # (0.10: 20/20 on seeds 1000-1009, both sides, paths 7.5 cm apart; 0.12: 19/20; 0.15: 0/20)
    reach_span=0.16,
)


class HammerMultimodalExpert(BentApproach, HammerObsExpert):
    """:class:`HammerObsExpert` with a hidden strategy per reach: the way to the handle bends
    toward the head or toward the handle's end, the side drawn when the reach starts (the
    episode's first, and again for a hammer that was lost).  The bend is ``reach_arc`` while
    the palm is ``reach_span`` or more from the reach's waypoint and shrinks to nothing on
    arrival, so both strategies grasp, lift and press the same way.

    One observation then gets two actions in the demos, as with Door's and Relocate's
    multimodal experts.  ``seed`` fixes the draws; ``sides`` records ``("reach", side)`` per
    reach."""

    MM_PARAMS = MULTIMODAL_PARAMS
    SEGMENT = "reach"
    PHASES = ("reach",)

    def _bent(self, obs):
        """The reach's action with its waypoint moved along the handle: the hammer as seen,
        shifted by the bend (which shrinks with the palm's distance to the unbent waypoint)."""
        obs = np.asarray(obs, dtype=float)
        hp = obs[36:39]
        waypoint = hp + np.array([0.0, self.p["gy"], self.p["gz"] + self.p["hover"]])
        d = float(np.linalg.norm(waypoint - obs[33:36]))
        along = _horizontal_unit(euler2mat(obs[39:42])[:, 0])
        bent = obs.copy()
        bent[36:39] = hp + self.sides[-1][1] * self.mm["reach_arc"] * min(1.0, d / self.mm["reach_span"]) * along
        return HammerObsExpert._plan(self, bent)[0]
