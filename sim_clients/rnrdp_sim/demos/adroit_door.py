"""Scripted feedback experts for ``AdroitHandDoor-v1``.

The door is latched: the lever (a bar along +x in front of the door) has to
be turned down about the latch axis (world +y) by about 1.2 rad before the
door swings open, toward the robot, about a vertical hinge at its +x edge.
Success is a hinge angle of 1.35 rad.  The arm's yaw (ARRy) runs out near
1.1 rad of door angle, so both experts let go of the lever while the door is
still swinging (it coasts on past 1.35 rad) and, if it stops short, go round
its free edge and push its back face.

``DoorObsExpert`` (the default) acts on the current 39-dim observation alone:
no timers, no integrators, nothing kept between calls, so a policy that sees
the observation can clone it.  Each call rebuilds the full state from ``obs``
(the arm slide ARTz, which the observation leaves out, from the palm position;
the randomised door position from the handle position) on a private model
copy, then picks the phase from what it sees:

* ``reach`` / ``slide`` / ``lower``: palm-to-lever vector in the lever's frame:
  behind and above the grip point, forward once level with it and high enough,
  down onto the lever once over it;
* ``grip``: the fingers close as the palm arrives (their observed closure widens
  the tolerance, so a closing hand keeps closing);
* ``turn`` / ``pull``: while the hand is closed and on the lever: roll it to a
  latch angle a lead ahead of the observed one, then (latch far enough, or door
  moving) follow the hinge arc a lead ahead of the observed door angle;
* ``release``: from a door angle of 0.7-0.85 rad the hand opens fast and backs
  off along the door's motion, so the door swings on;
* ``backoff`` / ``around`` / ``behind`` / ``push``: hand (open) in the door's frame:
  away from the lever, past the free edge, behind the door, press its back face.

Gains and goals blend continuously between neighbouring phases.  Every command
is relative to the observed state: the Cartesian goal is the observed grasp site
plus a capped step toward the phase's target, IK starts from the observed joint
angles, gravity is compensated at the observed pose (zero velocity), and the
finger commands are the observed finger angles plus a capped step.

``DoorTimedExpert`` is the first version, kept as the hard-to-clone baseline for
the learnability comparison: it switches phases on step counters and acts
through rate-limited integrators (commanded grasp position and hand posture, IK
warm-started from its own last target, latch and door-angle commands) that the
observation does not show, and it reads the simulator's qpos/qvel directly.

Both plan arm and wrist joint targets with IK on a private model (see
``adroit_common``) and turn them into gravity-compensated servo controls.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from .adroit_common import BentApproach, KinematicIK, ServoMap, cap, ctrl_to_action, hand_shape, ramp, rot_y, rot_z, smooth_toward

ENV_ID = "AdroitHandDoor-v1"
MAX_STEPS = 300

# qpos indices (== actuator indices for the 28 hand/arm actuators)
ARM = list(range(6))          # ARTz, ARRx, ARRy, ARRz, WRJ1, WRJ0
FF = [6, 7, 8, 9]
MF = [10, 11, 12, 13]
RF = [14, 15, 16, 17]
LF = [18, 19, 20, 21, 22]
TH = [23, 24, 25, 26, 27]
DOOR, LATCH = 28, 29

TIMED_PARAMS = dict(
    # grasp-site position relative to the handle site at the grip
    gx=0.0, gy=-0.06, gz=-0.025,
    back=0.07, above=0.035,          # approach offsets (behind, above)
    reach_steps=35, slide_steps=12, lower_steps=10, close_steps=15,
    reach_speed=0.008, slow_speed=0.004, turn_rate=0.05, pull_rate=0.04,
    latch_open=1.22,                 # turn until this latch angle
    phi_max=1.6,                     # never roll the latch command past this
    turn_lead=0.8,                   # roll command leads the latch angle (rad)
    pull_turn_lead=0.3,              # ... and while pulling
    lead=0.3,                        # pull target leads the door angle (rad)
    f_pre=(0.0, 0.0, 0.0), f_close=(1.3, 1.0, 0.5),
    th_pre=(0.0, 0.0, 0.0, 0.0, 0.0), th_close=(0.5, 1.1, 0.2, 0.4, -0.5),
    # while pulling, the palm orientation is only weakly asked for, and only
    # a part (yaw_gain) of the handle's yaw about the hinge
    w_rot_pull=0.1, yaw_gain=0.4,
    # second half: let go of the handle (fast, so the door keeps swinging),
    # go round the free edge and push the door's back face (door-local
    # offsets from the door centre, metres)
    release_at=1.05, release_steps=16, backoff=0.06, release_hand_rate=0.3,
    around_steps=25, behind_steps=25, around_speed=0.015,
    edge_out=-0.4, front_off=-0.15, back_off=0.15,
    push_x=-0.2, push_y=0.1, push_z=0.05, push_rate=0.03, push_lead=0.3,
    # IK pull toward the zero posture, per joint: the wrist servos are weak
    # (10 Nm/rad), so the arm should carry the load
    w_null=(0.02, 0.02, 0.02, 0.02, 0.2, 0.2),
    dq_max=0.03,                     # per-step limit on the arm/wrist joint targets
    kp_arm=(300.0, 150.0, 150.0, 0.0, 5.0, 5.0),
    kd_arm=(40.0, 10.0, 10.0, 0.0, 0.0, 0.0),
)


class DoorTimedExpert:
    """Timer- and integrator-driven Door expert (the hard-to-clone baseline)."""

    def __init__(self, env, params: dict | None = None):
        u = env.unwrapped
        self.u, self.m = u, u.model
        self.p = dict(TIMED_PARAMS)
        if params:
            self.p.update(params)
        self.ik = KinematicIK(self.m, "S_grasp", "palm", ARM, w_null=np.asarray(self.p["w_null"]))
        self.arm = ServoMap(self.m, ARM, ARM)
        self.hand = ServoMap(self.m, range(6, 28), range(6, 28))
        _, self.R0 = self.ik.fk(np.zeros(self.m.nq))
        self.latch_jid = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, "latch")
        self.hinge_jid = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, "door_hinge")
        self.door_bid = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "door")

    def reset(self, obs):
        d = self.u.data
        self.q_des = d.qpos.copy()
        self.p_cmd = d.site_xpos[self.u.grasp_site_id].copy()
        self.hand_cmd = d.qpos[6:28].copy()
        self.phase, self.t_phase = "reach", 0
        self.handle0 = d.site_xpos[self.u.handle_site_id].copy()
        self.latch_c = d.xanchor[self.latch_jid].copy()
        self.hinge_c = d.xanchor[self.hinge_jid].copy()
        self.door_c0 = d.xpos[self.door_bid].copy()
        self.phi_cmd = 0.0
        self.theta_cmd = 0.0
        off = np.array([self.p["gx"], self.p["gy"], self.p["gz"]])
        self.grip0 = self.handle0 + off  # S_grasp at the grip, latch closed

    def _hand_target(self, fingers, thumb):
        return hand_shape(fingers, thumb)

    def _grip_pose(self, phi, theta):
        """S_grasp position and palm rotation for latch angle phi, door angle theta."""
        Ry = rot_y(phi)
        p = self.latch_c + Ry @ (self.grip0 - self.latch_c)
        R = Ry @ self.R0
        p = self.hinge_c + rot_z(theta) @ (p - self.hinge_c)
        # the arm cannot yaw the hand as far as the handle turns: ask for a part
        return p, rot_z(self.p["yaw_gain"] * theta) @ R

    def _door_point(self, lx, ly, theta):
        """World point at door-local (lx, ly) (door-centre frame) for door angle theta."""
        local = self.door_c0 + np.array([lx, ly, 0.0]) - self.hinge_c
        local[2] = self.grip0[2] - self.hinge_c[2] + self.p["push_z"]
        return self.hinge_c + rot_z(theta) @ local

    def act(self, obs):
        p, d = self.p, self.u.data
        latch = float(d.qpos[LATCH])
        door = float(d.qpos[DOOR])
        pre = self._hand_target(np.array(p["f_pre"]), np.array(p["th_pre"]))
        closed = self._hand_target(np.array(p["f_close"]), np.array(p["th_close"]))
        back = np.array([0.0, -p["back"], p["above"]])
        above = np.array([0.0, 0.0, p["above"]])
        w_rot = None
        hand_rate = 0.08
        if self.phase == "reach":
            goal, R_des, speed, hand_goal = self.grip0 + back, self.R0, p["reach_speed"], pre
            if self.t_phase >= p["reach_steps"]:
                self._next("slide")
        elif self.phase == "slide":
            goal, R_des, speed, hand_goal = self.grip0 + above, self.R0, p["slow_speed"], pre
            if self.t_phase >= p["slide_steps"]:
                self._next("lower")
        elif self.phase == "lower":
            goal, R_des, speed, hand_goal = self.grip0, self.R0, p["slow_speed"], pre
            if self.t_phase >= p["lower_steps"]:
                self._next("grip")
        elif self.phase == "grip":
            s = min(1.0, (self.t_phase + 1) / p["close_steps"])
            goal, R_des, speed = self.grip0, self.R0, p["slow_speed"]
            hand_goal = (1 - s) * pre + s * closed
            if self.t_phase >= p["close_steps"] + 3:
                self._next("turn")
        elif self.phase == "turn":
            # lead the measured latch angle a little, rate limited
            self.phi_cmd = min(self.phi_cmd + p["turn_rate"], latch + p["turn_lead"], p["phi_max"])
            goal, R_des = self._grip_pose(self.phi_cmd, 0.0)
            speed, hand_goal = 0.02, closed
            if latch >= p["latch_open"]:
                self._next("pull")
                self.theta_cmd = door
        elif self.phase == "pull":
            self.theta_cmd = min(self.theta_cmd + p["pull_rate"], door + p["lead"], 1.57)
            # keep turning the latch a little while pulling (it must stay past ~1.2)
            self.phi_cmd = min(self.phi_cmd + p["turn_rate"], latch + p["pull_turn_lead"], p["phi_max"])
            goal, R_des = self._grip_pose(self.phi_cmd, self.theta_cmd)
            speed, hand_goal = 0.02, closed
            w_rot = p["w_rot_pull"]
            # the arm runs out of yaw (ARRy) before the door is open enough:
            # let go (the door swings on) and push it from its back face
            if door >= p["release_at"]:
                self._next("release")
                self.R_rel = d.xmat[self.ik.body].reshape(3, 3).copy()
                self.theta_rel = door
                self.p_rel = self.p_cmd.copy()
        else:  # release / around / behind / push: palm held as at the release
            R_des = rot_z(door - self.theta_rel) @ self.R_rel
            w_rot = p["w_rot_pull"]
            hand_goal, speed = pre, p["around_speed"]
            if self.phase == "release":
                # open the hand quickly, then back off, away from the handle
                away = self.p_rel - d.site_xpos[self.u.handle_site_id]
                away /= np.linalg.norm(away) + 1e-9
                goal = self.p_rel + (p["backoff"] if self.t_phase > p["release_steps"] // 2 else 0.0) * away
                hand_rate = p["release_hand_rate"]
                if self.t_phase >= p["release_steps"]:
                    self._next("around")
            elif self.phase == "around":
                goal = self._door_point(p["edge_out"], p["front_off"], door)
                if self.t_phase >= p["around_steps"]:
                    self._next("behind")
            elif self.phase == "behind":
                goal = self._door_point(p["edge_out"], p["back_off"], door)
                if self.t_phase >= p["behind_steps"]:
                    self._next("push")
                    self.theta_cmd = door
            else:  # push: press on the back face, leading the door angle
                self.theta_cmd = min(self.theta_cmd + p["push_rate"], door + p["push_lead"], 1.57)
                goal = self._door_point(p["push_x"], p["push_y"], self.theta_cmd)
                speed = 0.02
        self.p_cmd = smooth_toward(self.p_cmd, goal, speed, alpha=0.3)
        old_w = self.ik.w_rot
        if w_rot is not None:
            self.ik.w_rot = w_rot
        q_new = self.ik.solve(self.q_des, self.p_cmd, R_des, iters=4)
        # joint-space rate limit keeps the actions smooth where the IK jumps
        q_new[:6] = self.q_des[:6] + np.clip(q_new[:6] - self.q_des[:6], -p["dq_max"], p["dq_max"])
        self.q_des = q_new
        self.ik.w_rot = old_w
        self.hand_cmd = smooth_toward(self.hand_cmd, hand_goal, hand_rate)
        ctrl = np.zeros(self.m.nu)
        ctrl[:6] = self.arm.ctrl(d, self.q_des[:6], kp=np.asarray(p["kp_arm"]),
                                 kd=np.asarray(p["kd_arm"]))
        ctrl[6:] = self.hand.ctrl(d, self.hand_cmd)
        self.t_phase += 1
        return ctrl_to_action(self.m, ctrl)

    def _next(self, phase):
        self.phase, self.t_phase = phase, 0


# ----------------------------------------------------------------------------
# Observation-driven expert
# ----------------------------------------------------------------------------
OBS_PARAMS = dict(
    # grasp-site goal relative to the handle, in the lever's frame
    gx=0.0, gy=-0.03, gz=-0.025,
    back=0.1, above=0.035,           # approach waypoints (behind / above the grip point)
    tx=0.015, ty=0.01, tz=0.01,      # approach tolerances (full at 1x, none at 2x)
    tol_grip=0.02, tol_grip_closed=0.05,  # close the fingers within this of the grip point
    grip_ramp=0.01,                  # ... ramping the finger goal over this distance
    tol_hold=0.07,                   # a closed hand this near the grip point holds the lever
    step_far=0.05, step_near=0.03,   # Cartesian step cap toward the goal (m)
    step_turn=0.12,                  # ... while holding the lever
    g_turn=(0.25, 0.45),             # closure fraction at which the roll ramps in
    turn_lead=0.6, pull_turn_lead=0.3, phi_max=1.6,
    latch_ramp=(1.1, 1.25),          # latch angle over which the pull ramps in
    door_ramp=(0.03, 0.1),           # ... or door angle
    lead=0.3,                        # pull: door-angle lead (rad)
    w_rot_reach=0.1, w_rot_turn=0.3, w_rot_pull=0.1, yaw_gain=0.4,
    release_at=(0.7, 0.85), door_lost=0.4,  # let go here; with the door this far open and no grip, push
    g_open=0.2, backoff=0.08, backoff_ramp=0.02, backoff_dir=(0.0, -1.0, 0.0), backoff_step=0.05,
    edge_out=-0.4, front_off=-0.2, back_off=0.15, behind_y=0.0, edge_tol=0.03, route_ramp=0.05,
    w_rot_free=0.1,                  # after letting go: only keep the palm from turning
    push_x=-0.15, push_y=0.07, push_z=0.05, push_lead=0.3, press_x=(-0.3, -0.2),
    step_around=0.12, step_push=0.1,
    f_pre=(0.0, 0.0, 0.0), f_close=(1.3, 1.0, 0.5),
    th_pre=(0.0, 0.0, 0.0, 0.0, 0.0), th_close=(0.5, 1.1, 0.2, 0.4, -0.5),
    finger_step=0.2,                 # finger command: observed angle + at most this (x joint range)
    finger_step_release=1.0,         # ... when letting go (fast, so the door swings on)
    w_null=(0.01, 0.01, 0.01, 0.01, 0.02, 0.02),
    dq_max=0.4,                      # cap on the arm/wrist target's distance from the observed angle
    kp_arm=(300.0, 150.0, 150.0, 0.0, 5.0, 5.0),
    ik_iters=6,
)


class DoorObsExpert:
    """Door expert whose action is a function of the current 39-dim observation only.

    No timers and no integrators: every call rebuilds the full state from ``obs``
    (the unobserved arm slide ``ARTz`` from the palm position, the randomised door
    position from the handle position) on a private model copy, picks the phase
    from the observed geometry and returns servo commands relative to the observed
    joint angles.  ``reset`` does nothing.
    """

    def __init__(self, env, params: dict | None = None):
        self.p = dict(OBS_PARAMS)
        unknown = set(params or {}) - set(OBS_PARAMS)
        if unknown:
            raise KeyError(f"unknown DoorObsExpert params: {sorted(unknown)}")
        self.p.update(params or {})
        p = self.p
        m = copy.deepcopy(env.unwrapped.model)  # constants only; the door frame is put at 0
        nid = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        B, J, S = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_SITE
        m.body_pos[nid(B, "frame")] = 0.0
        self.m, self.d = m, mujoco.MjData(m)
        self.grasp_sid, self.handle_sid = nid(S, "S_grasp"), nid(S, "S_handle")
        self.latch_bid, self.door_bid = nid(B, "latch"), nid(B, "door")
        self.artz_jid = nid(J, "ARTz")
        self.ik = KinematicIK(m, "S_grasp", "palm", ARM, w_null=np.asarray(p["w_null"]))
        self.arm = ServoMap(m, ARM, ARM)
        self.hand = ServoMap(m, range(6, 28), range(6, 28))
        self._bias = np.zeros(m.nv)
        # constants of the zero pose (door frame at the origin)
        d = self.d
        mujoco.mj_kinematics(m, d)
        self.R0 = d.xmat[self.ik.body].reshape(3, 3).copy()
        self.artz_axis = d.xaxis[self.artz_jid].copy()
        self.A0 = d.xanchor[nid(J, "latch")].copy()
        self.H = d.xanchor[nid(J, "door_hinge")].copy()
        self.off = np.array([p["gx"], p["gy"], p["gz"]])
        self.G0 = d.site_xpos[self.handle_sid] + self.off
        self.door0 = d.xpos[self.door_bid].copy()
        self.pre = self._hand_target(p["f_pre"], p["th_pre"])
        self.closed = self._hand_target(p["f_close"], p["th_close"])
        self._grip_idx = np.array([FF[1], FF[2], MF[1], MF[2], RF[1], RF[2]])
        self._grip_full = float(np.sum(self.closed[self._grip_idx - 6]))
        span = m.actuator_ctrlrange[6:28, 1] - m.actuator_ctrlrange[6:28, 0]
        self.f_step = p["finger_step"] * span
        self.f_step_release = p["finger_step_release"] * span

    def reset(self, obs):  # nothing to remember
        pass

    @staticmethod
    def _hand_target(fingers, thumb):
        return hand_shape(fingers, thumb)

    def _observe(self, obs):
        """Full qpos, door-frame position and gravity from one observation."""
        m, d = self.m, self.d
        q = np.zeros(m.nq)
        q[1:28] = obs[0:27]
        q[LATCH], q[DOOR] = obs[27], obs[28]
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        # ARTz is the root slide: the palm moves along its axis, one for one
        q[0] = float(np.dot(obs[29:32] - d.site_xpos[self.grasp_sid], self.artz_axis))
        d.qpos[0] = q[0]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)  # zero velocity: gravity only
        frame = obs[32:35] - d.site_xpos[self.handle_sid]
        return q, frame

    def _grip_point(self, frame, phi, theta):
        """S_grasp goal for latch angle phi and door angle theta."""
        return frame + self.H + rot_z(theta) @ (self.A0 - self.H + rot_y(phi) @ (self.G0 - self.A0))

    def _door_point(self, frame, lx, ly, theta):
        """World point at door-local (lx, ly) (door-centre frame) for door angle theta."""
        local = self.door0 + np.array([lx, ly, 0.0]) - self.H
        local[2] = self.G0[2] - self.H[2] + self.p["push_z"]
        return frame + self.H + rot_z(theta) @ local

    def act(self, obs):
        return self._plan(obs)[0]

    def phase(self, obs) -> str:
        """The phase ``act`` picks for this observation (for inspection only)."""
        return self._plan(obs)[1]

    def _plan(self, obs):
        obs = np.asarray(obs, dtype=float)
        p, d = self.p, self.d
        q, frame = self._observe(obs)
        latch, door = float(obs[27]), float(obs[28])
        palm, handle = obs[29:32], obs[32:35]
        R_L = d.xmat[self.latch_bid].reshape(3, 3)
        dd = R_L.T @ (palm - handle) - self.off      # palm vs grip point, lever frame
        dist = float(np.linalg.norm(dd))
        grip = float(np.sum(q[self._grip_idx])) / self._grip_full  # finger closure, 0..~1
        holding = grip >= p["g_turn"][0] and dist < p["tol_hold"]
        s_rel = ramp(door, *p["release_at"])        # 0 -> 1: let go of the lever

        w_rot, R_des, hand_goal, step = p["w_rot_turn"], self.R0, self.pre, p["step_far"]
        f_step = self.f_step
        second = s_rel > 0 or (door >= p["door_lost"] and not holding)
        if holding and (not second or grip > p["g_open"]):
            # turn the lever, then pull along the hinge arc; the roll and the pull
            # ramp in with the closure and the latch angle.  Near release_at the
            # hand opens (fast) while it keeps pulling, so the door swings on.
            s_turn = ramp(grip, *p["g_turn"])
            # pull once the latch is turned far enough, or the door has moved
            # (then the bolt is clear of the frame whatever the latch angle)
            s_pull = max(ramp(latch, *p["latch_ramp"]), ramp(door, *p["door_ramp"]))
            lead_phi = (1 - s_pull) * p["turn_lead"] + s_pull * p["pull_turn_lead"]
            phi = min(latch + s_turn * lead_phi, p["phi_max"])
            theta = min(door + s_pull * p["lead"], 1.57)
            goal = self._grip_point(frame, phi, theta)
            R_des = rot_z(p["yaw_gain"] * theta) @ rot_y(phi) @ self.R0
            w_rot = (1 - s_pull) * p["w_rot_turn"] + s_pull * p["w_rot_pull"]
            hand_goal = self.closed + s_rel * (self.pre - self.closed)
            if s_rel > 0:  # ... and back away from the lever as it opens
                away = R_L @ np.asarray(p["backoff_dir"], dtype=float)
                v_back = p["backoff_step"] * away / np.linalg.norm(away)
                goal = palm + (1 - s_rel) * cap(goal - palm, p["step_turn"]) + s_rel * v_back
            f_step = self.f_step + s_rel * (self.f_step_release - self.f_step)
            step = p["step_turn"]
            phase = "release" if s_rel > 0 else ("pull" if s_pull > 0 else "turn")
        elif not second:
            # approach, one continuous route in the lever frame: behind and above
            # the grip point; forward once level with it and high enough; down
            # onto the lever once over it.  The fingers close as the palm arrives
            # (the closure widens the tolerance, so a closing hand keeps closing).
            R_des, w_rot = rot_z(p["yaw_gain"] * door) @ rot_y(latch) @ self.R0, p["w_rot_reach"]
            hx = ramp(2 * p["tx"] - abs(dd[0]), 0.0, p["tx"])
            fwd = hx * ramp(dd[2] - (p["above"] - 2 * p["tz"]), 0.0, p["tz"])
            over = hx * ramp(dd[1] + 2 * p["ty"], 0.0, p["ty"])
            y_g = -p["back"] * (1.0 - max(fwd, over))
            goal = (self._grip_point(frame, latch, door)
                    + R_L @ np.array([0.0, y_g, p["above"] * (1.0 - over)]))
            step = p["step_far"] + max(fwd, over) * (p["step_near"] - p["step_far"])
            tol = p["tol_grip"] + grip * (p["tol_grip_closed"] - p["tol_grip"]) / p["g_turn"][1]
            s_close = over * ramp(tol - dist, 0.0, p["grip_ramp"])
            hand_goal = self.pre + s_close * (self.closed - self.pre)
            if s_close > 0:
                phase = "grip"
            else:
                phase = "lower" if over >= 0.5 else ("slide" if fwd >= 0.5 else "reach")
        else:
            # let go, go round the free edge and push the door's back face: one
            # continuous route in the door frame (front of the door -> past its
            # free edge -> behind it -> pressing its back face ahead of the door)
            w_rot, R_des = p["w_rot_free"], d.xmat[self.ik.body].reshape(3, 3).copy()
            R_D = d.xmat[self.door_bid].reshape(3, 3)
            hand = d.xpos[self.ik.body].copy()  # palm body centre: the hand's bulk
            x, y, _ = R_D.T @ (hand - (frame + d.xpos[self.door_bid]))  # ... in the door frame
            s_past = ramp(p["edge_out"] + p["edge_tol"] - x, 0.0, p["route_ramp"])
            s_in = ramp(y, p["behind_y"], p["behind_y"] + 0.04) * ramp(-x, 0.0, p["route_ramp"])
            y_t = p["front_off"] + s_past * (p["back_off"] - p["front_off"])
            px = p["edge_out"] + s_in * (p["push_x"] - p["edge_out"])
            # press (aim ahead of the door angle) only once over the door leaf
            lead = p["push_lead"] * ramp(x, *p["press_x"])
            goal = ((1 - s_in) * self._door_point(frame, p["edge_out"], y_t, door)
                    + s_in * self._door_point(frame, px, p["push_y"], min(door + lead, 1.57)))
            step = p["step_around"] + s_in * (p["step_push"] - p["step_around"])
            goal = palm + (goal - hand)  # the IK moves S_grasp: shift the hand's goal onto it
            phase = "push" if s_in >= 0.5 else ("behind" if s_past >= 0.5 else "around")
            # near the lever, first back away from it (in its frame), blending
            # into the route as the distance grows
            w_b = ramp(p["backoff"] - dist, 0.0, p["backoff_ramp"]) if y < 0 else 0.0
            if w_b > 0:
                away = R_L @ np.asarray(p["backoff_dir"], dtype=float)
                v = (w_b * p["backoff_step"] * away / np.linalg.norm(away)
                     + (1 - w_b) * cap(goal - palm, step))
                goal, step, phase = palm + v, np.inf, "backoff"

        p_des = palm + cap(goal - palm, step)
        old_w = self.ik.w_rot
        self.ik.w_rot = w_rot
        q_ik = self.ik.solve(q, p_des, R_des, iters=int(p["ik_iters"]))
        self.ik.w_rot = old_w
        q_des = q[:6] + np.clip(q_ik[:6] - q[:6], -p["dq_max"], p["dq_max"])
        hand_des = q[6:28] + np.clip(hand_goal - q[6:28], -f_step, f_step)
        ctrl = np.zeros(self.m.nu)
        kp = np.asarray(p["kp_arm"])
        ctrl[:6] = (self.arm.k * q_des + self._bias[:6] + kp * (q_des - q[:6])) / self.arm.gain
        ctrl[6:] = (self.hand.k * hand_des + self._bias[6:28]) / self.hand.gain
        return ctrl_to_action(self.m, ctrl), phase


# ----------------------------------------------------------------------------
# A multimodal expert: the same observation, one of two approaches
# ----------------------------------------------------------------------------
MULTIMODAL_PARAMS = dict(
    reach_arc=0.08,   # sideways offset (along the lever) of the approach at reach_span or more from its waypoint, m
    reach_span=0.16,
)


class DoorMultimodalExpert(BentApproach, DoorObsExpert):
    """:class:`DoorObsExpert` with a hidden strategy per approach: the way to the lever
    bends to one side or the other along the lever, the side drawn when the approach
    starts (the episode's first, and again after a grip that slipped).  The bend is
    ``reach_arc`` while the palm is ``reach_span`` or more from the approach's waypoint and
    shrinks to nothing on arrival, so both strategies grip, turn and pull the same way.

    The demos then hold two modes for one observation, as Relocate's multimodal expert's
    do (the paper's Table 1 setting).  ``seed`` fixes the draws (``rnrdp-demos`` passes the
    episode's seed); ``sides`` records each approach's ``("approach", side)``, as Relocate's
    multimodal expert records its segments."""

    MM_PARAMS = MULTIMODAL_PARAMS
    SEGMENT = "approach"
    PHASES = ("reach", "slide", "lower")

    def _bent(self, obs):
        """The approach's action with its waypoint moved sideways: :meth:`DoorObsExpert._plan`
        once more, its grip point shifted along the lever by the bend (which shrinks with the
        palm's distance to the unbent waypoint)."""
        obs = np.asarray(obs, dtype=float)
        _, frame = self._observe(obs)
        R_L = self.d.xmat[self.latch_bid].reshape(3, 3)
        goal0 = self._grip_point(frame, float(obs[27]), float(obs[28])) + R_L @ np.array(
            [0.0, -self.p["back"], self.p["above"]])
        d = float(np.linalg.norm(goal0 - obs[29:32]))
        shift = self.sides[-1][1] * self.mm["reach_arc"] * min(1.0, d / self.mm["reach_span"]) * R_L[:, 0]
        bent = np.array(obs, dtype=float)
        bent[32:35] = obs[32:35] + shift  # the handle as seen, moved: the route follows it
        return DoorObsExpert._plan(self, bent)[0]
