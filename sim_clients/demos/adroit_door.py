"""Scripted feedback expert for ``AdroitHandDoor-v1``.

The door is latched: the lever (a bar along +x in front of the door) has to
be turned down about the latch axis (world +y) by about 1.2 rad before the
door swings open, toward the robot, about a vertical hinge at its +x edge.
Success is a hinge angle of 1.35 rad.

Phases:

1. ``reach``/``slide``/``lower``: bring the hand, palm down with the fingers
   pointing at the door, behind and above the bar; slide forward so the
   fingers lie over it, then lower onto it.
2. ``grip``:    curl the fingers (thumb under) round the bar.
3. ``turn``:    roll the gripped hand about the latch axis (closed loop on
   the measured latch angle) until the latch is free.
4. ``pull``:    move the gripped bar along the door's arc about the hinge,
   a little ahead of the measured door angle.  The arm's yaw (ARRy) runs
   out near 1.2 rad of door angle, so at ``release_at`` the hand
5. ``release``s the bar while the door is still swinging (its momentum
   carries it past 1.35 rad in most episodes), then goes ``around`` the free
   edge and ``behind`` the door and ``push``es its back face to keep it open.

Arm and wrist joint targets come from IK on a private model copy; controls
are gravity compensated (see ``adroit_common``) and the joint targets are
rate limited so the actions stay smooth.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .adroit_common import KinematicIK, ServoMap, ctrl_to_action, rot_y, rot_z, smooth_toward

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

DEFAULT_PARAMS = dict(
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


class DoorExpert:
    def __init__(self, env, params: dict | None = None):
        u = env.unwrapped
        self.u, self.m = u, u.model
        self.p = dict(DEFAULT_PARAMS)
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
        h = np.zeros(22)
        mcp, pip, dip = fingers
        for f in (FF, MF, RF):
            h[f[1] - 6], h[f[2] - 6], h[f[3] - 6] = mcp, pip, dip
        h[LF[2] - 6], h[LF[3] - 6], h[LF[4] - 6] = mcp, pip, dip
        h[TH[0] - 6:TH[4] - 6 + 1] = thumb
        return h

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
