"""Scripted feedback expert for ``AdroitHandRelocate-v1``.

Phases (switched on time and on the measured state, never on hidden info
beyond the simulator state the observation already encodes):

1. ``reach``:   move the grasp site above the ball, palm level, fingers
   slightly curled and the thumb swung under the palm.
2. ``descend``: lower the palm onto the ball (the arm tilts forward with
   ARRx while the wrist extends, keeping the palm level).
3. ``close``:   curl the fingers and thumb around the ball.
4. ``carry``:   lift and move so the *ball* goes to the target (closed loop on
   the ball-to-target vector), then hold it there.

Arm and wrist joint targets come from IK on a private model copy; controls
are gravity compensated (see ``adroit_common``).  Targets are rate limited so
the actions are smooth.
"""

from __future__ import annotations

import numpy as np

from .adroit_common import KinematicIK, ServoMap, ctrl_to_action, rot_x, smooth_toward

ENV_ID = "AdroitHandRelocate-v1"
MAX_STEPS = 400

# Finger joint indices (qpos == actuator index for the hand).
FF = [8, 9, 10, 11]
MF = [12, 13, 14, 15]
RF = [16, 17, 18, 19]
LF = [20, 21, 22, 23, 24]
TH = [25, 26, 27, 28, 29]

DEFAULT_PARAMS = dict(
    # grasp-site offset from the ball centre at the grasp (world frame)
    gx=0.0, gy=-0.02, gz=0.0,
    hover=0.07,          # height above the grasp point while reaching
    pitch=0.0,           # palm pitch (fingers down > 0) during the grasp
    reach_steps=70, descend_steps=40, close_steps=40,
    reach_speed=0.008, descend_speed=0.004, carry_speed=0.006,
    lift=0.06,           # first lift this much before moving sideways
    # finger targets: preshape and closed (MCP, PIP, DIP)
    f_pre=(0.15, 0.1, 0.1), f_close=(1.2, 1.2, 1.0),
    # thumb: THJ4, THJ3, THJ2, THJ1, THJ0 preshape and closed
    th_pre=(0.3, 0.6, 0.0, 0.0, 0.0), th_close=(0.6, 1.2, 0.2, 0.5, -0.6),
    # extra feedback per arm/wrist joint, sized to each joint's inertia: the
    # controls are held for 10 ms, so light joints (ARRz, wrist) get little
    kp_arm=(300.0, 300.0, 300.0, 150.0, 150.0, 0.0, 5.0, 5.0),
    kd_arm=(40.0, 40.0, 40.0, 10.0, 10.0, 0.0, 0.0, 0.0),
)


class RelocateExpert:
    def __init__(self, env, params: dict | None = None):
        self.env = env
        u = env.unwrapped
        self.u = u
        self.m = u.model
        self.p = dict(DEFAULT_PARAMS)
        if params:
            self.p.update(params)
        self.ik = KinematicIK(self.m, "S_grasp", "palm", range(8))
        self.arm = ServoMap(self.m, range(8), range(8))
        self.hand = ServoMap(self.m, range(8, 30), range(8, 30))
        q0 = np.zeros(self.m.nq)
        _, self.R0 = self.ik.fk(q0)

    # ------------------------------------------------------------------
    def reset(self, obs):
        d = self.u.data
        self.t = 0
        self.q_des = d.qpos.copy()
        self.p_cmd = d.site_xpos[self.u.S_grasp_site_id].copy()
        self.hand_cmd = d.qpos[8:30].copy()
        self.phase = "reach"
        self.t_phase = 0
        self.ball0 = d.xpos[self.u.obj_body_id].copy()
        self.carry_goal = None

    def _hand_target(self, fingers, thumb):
        h = np.zeros(22)
        mcp, pip, dip = fingers
        for f in (FF, MF, RF):
            h[f[1] - 8], h[f[2] - 8], h[f[3] - 8] = mcp, pip, dip
        h[LF[2] - 8], h[LF[3] - 8], h[LF[4] - 8] = mcp, pip, dip
        h[TH[0] - 8:TH[4] - 8 + 1] = thumb
        return h

    def act(self, obs):
        p, d, u = self.p, self.u.data, self.u
        ball = d.xpos[u.obj_body_id].copy()
        target = d.site_xpos[u.target_obj_site_id].copy()
        grasp = d.site_xpos[u.S_grasp_site_id].copy()
        off = np.array([p["gx"], p["gy"], p["gz"]])
        pre = np.array(p["f_pre"]), np.array(p["th_pre"])
        closed = np.array(p["f_close"]), np.array(p["th_close"])

        if self.phase == "reach":
            goal = ball + off + np.array([0, 0, p["hover"]])
            speed = p["reach_speed"]
            hand_goal = self._hand_target(*pre)
            if self.t_phase >= p["reach_steps"]:
                self._next("descend")
        elif self.phase == "descend":
            goal = ball + off
            speed = p["descend_speed"]
            hand_goal = self._hand_target(*pre)
            if self.t_phase >= p["descend_steps"]:
                self._next("close")
                self.p_goal_hold = goal
        elif self.phase == "close":
            goal = self.p_goal_hold
            speed = p["descend_speed"]
            s = min(1.0, (self.t_phase + 1) / p["close_steps"])
            hand_goal = (1 - s) * self._hand_target(*pre) + s * self._hand_target(*closed)
            if self.t_phase >= p["close_steps"] + 10:
                self._next("carry")
                self.lift_z = grasp[2] + p["lift"]
        else:  # carry: drive the ball to the target
            hand_goal = self._hand_target(*closed)
            speed = p["carry_speed"]
            goal = grasp + (target - ball)
            if self.t_phase < 30:
                goal = np.array([grasp[0], grasp[1], max(self.lift_z, grasp[2])])
        R_des = rot_x(-p["pitch"]) @ self.R0
        self.p_cmd = smooth_toward(self.p_cmd, goal, speed, alpha=0.3)
        self.q_des = self.ik.solve(self.q_des, self.p_cmd, R_des, iters=4)
        self.hand_cmd = smooth_toward(self.hand_cmd, hand_goal, 0.08)
        ctrl = np.zeros(30)
        ctrl[:8] = self.arm.ctrl(d, self.q_des[:8], kp=np.asarray(p["kp_arm"]),
                                 kd=np.asarray(p["kd_arm"]))
        ctrl[8:] = self.hand.ctrl(d, self.hand_cmd)
        self.t += 1
        self.t_phase += 1
        return ctrl_to_action(self.m, ctrl)

    def _next(self, phase):
        self.phase = phase
        self.t_phase = 0

