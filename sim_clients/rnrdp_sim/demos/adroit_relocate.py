"""Scripted experts for ``AdroitHandRelocate-v1``.

:class:`RelocateObsExpert` (the default, ``rnrdp-demos adroit --expert observed``) acts on
the observation alone: ``act(obs)`` is a pure function of the current 39-dim observation
(30 hand/arm joint positions, palm-ball, palm-target and ball-target vectors), so a
policy that sees it can in principle reproduce every action.  Each step it

* recovers the palm (forward kinematics of the observed joints), the ball and the target;
* picks its phase from that state: *reach* (over the ball, the hover height shrinking with
  the horizontal distance, so reaching and descending are one continuous move), *close*
  (palm at the grasp point, or fingers already part-closed near it), *carry* (fingers
  wrapped round the ball, or the ball lifted in the hand): lift, then drive the ball to
  the target;
* solves IK from the observed joints to a point a few cm along the way, and limits the
  joint step; fingers move a bounded step from their observed position toward the open or
  closed shape, gripping harder as the observed closure grows;
* adds gravity compensation computed at the observed joints and zero velocity.

No timer, no integrator, no warm start: nothing it uses is hidden from the policy, and a
dropped ball is simply reached for again.

:class:`RelocateTimedExpert` is the first expert, kept as the hard-to-clone baseline for the
learnability comparison (``rnrdp-demos check``): it switches phase on step counters and acts
through rate-limited command integrators, none of which the observation shows, so policies
trained on its demos cannot tell "step 39 of descend" from "step 40" (an MLP that fits its
actions to 3e-5 succeeds in 1 of 20 closed-loop episodes).
"""

from __future__ import annotations

import numpy as np

from .adroit_common import KinematicIK, ServoMap, cap, ctrl_to_action, hand_shape, rot_x, smooth_toward

ENV_ID = "AdroitHandRelocate-v1"
MAX_STEPS = 400

# Finger joint indices (qpos == actuator index for the hand).
FF = [8, 9, 10, 11]
MF = [12, 13, 14, 15]
RF = [16, 17, 18, 19]
LF = [20, 21, 22, 23, 24]
TH = [25, 26, 27, 28, 29]

TIMED_PARAMS = dict(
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


class RelocateTimedExpert:
    """The timed expert (phases on step counters, command integrators).

    Scripted feedback expert for ``AdroitHandRelocate-v1``.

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
    def __init__(self, env, params: dict | None = None):
        self.env = env
        u = env.unwrapped
        self.u = u
        self.m = u.model
        self.p = dict(TIMED_PARAMS)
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
        return hand_shape(fingers, thumb)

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



# ----------------------------------------------------------------------------
# The observation-driven expert (default)
# ----------------------------------------------------------------------------
OBS_PARAMS = dict(
    # grasp-site offset from the ball centre at the grasp (world frame)
    gx=0.0, gy=-0.02, gz=-0.015,  # a little below the centre: a deeper, firmer grasp
    hover=0.07,          # height over the grasp point while far from it
    hover_slope=2.0,     # hover height per metre of horizontal distance (reach and descend are one move)
    close_r=0.025,       # start closing within this distance of the grasp point ...
    close_hold_r=0.05,   # ... and keep closing within this one once the fingers are part-closed
    grasp_r=0.04,        # fingers wrapped and the ball this close: it is in the hand
    hold_r=0.08,         # a lifted ball this close is still in the hand (it shifts as it is carried)
    rest_z=0.035,        # ball centre height on the table
    lift_z=0.10,         # lift the ball to this height before heading for the target
    lead=0.03,           # IK target: this far along the way to the goal
    ik_iters=8,
    dq_max=0.02,         # per-step limit on the arm/wrist joint targets (rad or m)
    f_pre=(0.15, 0.1, 0.1), f_close=(1.2, 1.2, 1.0),
    th_pre=(0.3, 0.6, 0.0, 0.0, 0.0), th_close=(0.6, 1.2, 0.2, 0.5, -0.6),
    # finger step from the observed position toward the target shape, rad: opening,
    # closing (never more than max_norm_step of a joint's control half-range, so the
    # fingers start closing without a jump), and gripping: blended in as the observed
    # closure grows from 0.4 to 0.7, a firm hold that the action noise of a learned
    # policy does not shake loose
    open_rate=0.08, close_rate=0.25, grip_rate=2.0,
    max_norm_step=0.3,
    kp_arm=(300.0, 300.0, 300.0, 150.0, 150.0, 0.0, 5.0, 5.0),
)

REACH, CLOSE, CARRY = "reach", "close", "carry"


class RelocateObsExpert:
    """Relocate expert whose action is a pure function of the current observation.

    ``obs (39,)``: ``[0:30]`` arm, wrist and finger joint positions, ``[30:33]`` palm - ball,
    ``[33:36]`` palm - target, ``[36:39]`` ball - target.  ``act(obs) -> (30,)`` float32 in
    [-1, 1].  The env is read only for its model (kinematics, actuator constants).
    """

    def __init__(self, env, params: dict | None = None):
        import mujoco

        self._mj = mujoco
        self.m = env.unwrapped.model
        self.p = dict(OBS_PARAMS)
        if params:
            self.p.update(params)
        p = self.p
        self.ik = KinematicIK(self.m, "S_grasp", "palm", range(8))
        self.arm = ServoMap(self.m, range(8), range(8))
        self.hand = ServoMap(self.m, range(8, 30), range(8, 30))
        self._grav = mujoco.MjData(self.m)  # gravity at the observed joints, zero velocity
        _, self.R0 = self.ik.fk(np.zeros(self.m.nq))
        self.pre = hand_shape(p["f_pre"], p["th_pre"])
        self.closed = hand_shape(p["f_close"], p["th_close"])
        span = self.closed - self.pre
        self._flex = np.abs(span) > 0.2  # joints whose position says how closed the hand is
        lo, hi = self.m.actuator_ctrlrange[8:30, 0], self.m.actuator_ctrlrange[8:30, 1]
        self._hand_step_cap = p["max_norm_step"] * 0.5 * (hi - lo)
        self.last_phase = None  # for inspection only: act() never reads it

    def reset(self, obs) -> None:  # nothing to remember between steps
        self.last_phase = None

    def closure(self, q_hand: np.ndarray) -> float:
        """How far the observed fingers are from the open shape toward the closed one."""
        f = self._flex
        return float(np.clip(np.mean((q_hand[f] - self.pre[f]) / (self.closed - self.pre)[f]), 0.0, 1.5))

    def _gravity(self, q: np.ndarray) -> np.ndarray:
        d = self._grav
        d.qpos[:] = 0.0
        d.qpos[:30] = q
        d.qvel[:] = 0.0
        self._mj.mj_fwdPosition(self.m, d)
        self._mj.mj_rne(self.m, d, 0, d.qfrc_bias)
        return d.qfrc_bias[:30].copy()

    def plan(self, obs) -> tuple[str, np.ndarray, np.ndarray, float]:
        """``(phase, grasp-site goal (3,), hand shape goal (22,), per-joint finger step (22,) rad)``."""
        p = self.p
        q = np.asarray(obs[:30], dtype=float)
        q_full = np.zeros(self.m.nq)
        q_full[:30] = q
        palm, _ = self.ik.fk(q_full)
        ball = palm - obs[30:33]
        target = palm - obs[33:36]
        grasp_pt = ball + np.array([p["gx"], p["gy"], p["gz"]])
        err = grasp_pt - palm
        dist, dxy = float(np.linalg.norm(err)), float(np.linalg.norm(err[:2]))
        c = self.closure(q[8:30])
        lifted = ball[2] > p["rest_z"] + 0.015
        # the grip tightens continuously with the observed closure, so the switch from
        # closing to carrying does not jump the finger commands
        w = float(np.clip((c - 0.4) / 0.3, 0.0, 1.0))
        grip = (1.0 - w) * np.minimum(p["close_rate"], self._hand_step_cap) + w * p["grip_rate"]
        if (c > 0.6 and dist < p["grasp_r"]) or (lifted and dist < p["hold_r"]):
            if ball[2] < p["lift_z"]:  # lift first, drifting toward the target
                goal = palm + np.array([0.0, 0.0, p["lift_z"] - ball[2]])
                goal[:2] += 0.3 * (target - ball)[:2]
            else:
                goal = palm + (target - ball)
            return CARRY, goal, self.closed, grip
        if dist < p["close_r"] or (c > 0.25 and dist < p["close_hold_r"]):
            return CLOSE, grasp_pt, self.closed, grip
        # fingers still (part-)closed from a failed grasp: rise while they open, rather than
        # press them onto the ball
        hover = min(p["hover"], max(p["hover_slope"] * max(dxy - 0.01, 0.0), p["hover"] * min(1.0, 2.0 * c)))
        return REACH, grasp_pt + np.array([0.0, 0.0, hover]), self.pre, np.minimum(p["open_rate"], self._hand_step_cap)

    def act(self, obs) -> np.ndarray:
        p = self.p
        q = np.asarray(obs[:30], dtype=float)
        phase, goal, hand_goal, hand_step = self.plan(obs)
        self.last_phase = phase
        q_full = np.zeros(self.m.nq)
        q_full[:30] = q
        palm, _ = self.ik.fk(q_full)
        # IK from the observed joints (no warm start) toward a point a little way along
        q_ik = self.ik.solve(q_full, palm + cap(goal - palm, p["lead"]), self.R0, iters=p["ik_iters"])
        q_arm = q[:8] + np.clip(q_ik[:8] - q[:8], -p["dq_max"], p["dq_max"])
        grav = self._gravity(q)
        ctrl = np.zeros(30)
        ctrl[:8] = (self.arm.k * q_arm + grav[:8] + np.asarray(p["kp_arm"]) * (q_arm - q[:8])) / self.arm.gain
        q_hand = q[8:30] + np.clip(hand_goal - q[8:30], -hand_step, hand_step)
        ctrl[8:] = (self.hand.k * q_hand + grav[8:30]) / self.hand.gain
        return ctrl_to_action(self.m, ctrl)



# ----------------------------------------------------------------------------
# A multimodal expert: the same observation, one of two strategies
# ----------------------------------------------------------------------------
MULTIMODAL_PARAMS = dict(
    reach_arc=0.06,      # sideways offset of the approach at a horizontal distance of reach_span or more, m
    reach_span=0.12,
    carry_arc=0.5,       # sideways offset of the carry per metre of ball-target distance ...
    carry_arc_max=0.08,  # ... at most this much, m
)


class RelocateMultimodalExpert(RelocateObsExpert):
    """:class:`RelocateObsExpert` with a hidden strategy per segment: the approach to the
    ball and the carry to the target each bend to the left or to the right of the straight
    line, the side drawn at random when the segment starts (the episode's first reach, a
    reach again after a dropped ball, each carry).  The bend shrinks to nothing at the
    segment's end, so both strategies grasp and place the same way.

    So the demos hold two modes for the same observation, as human demos do and the
    observation-driven experts' do not: the paper's Table 1 setting, where a policy that
    re-plans every action may bounce between modes (Diffusion Policy at T_a = 1) and one
    that commits to a chunk does not.  ``seed`` fixes the draws (``rnrdp-demos`` passes the
    episode's seed); ``sides`` records each segment's ``(phase, side)`` for inspection.
    """

    def __init__(self, env, params: dict | None = None, seed: int | None = None):
        params = dict(params or {})  # the caller's dict is left as it is
        mm = {k: params.pop(k) for k in list(params) if k in MULTIMODAL_PARAMS}
        super().__init__(env, params)
        self.mm = {**MULTIMODAL_PARAMS, **mm}
        self.rng = np.random.default_rng(seed)
        self.sides: list[tuple[str, int]] = []
        self._bend = {REACH: np.zeros(3), CARRY: np.zeros(3)}  # side * axis of the current segments
        self._segment: str | None = None

    def reset(self, obs) -> None:
        super().reset(obs)
        self.sides = []
        self._segment = None

    def _draw(self, phase: str, way: np.ndarray) -> None:
        """A segment starts: its side, and the horizontal axis it bends along, kept for the
        segment (perpendicular to its way at the start: an axis that turned with the
        palm would make it circle the goal)."""
        side = 1 if self.rng.random() < 0.5 else -1
        d = float(np.linalg.norm(way))
        axis = np.array([-way[1], way[0], 0.0]) / d if d > 1e-6 else np.array([1.0, 0.0, 0.0])
        self._bend[phase] = side * axis
        self.sides.append((phase, side))

    def plan(self, obs) -> tuple[str, np.ndarray, np.ndarray, float]:
        phase, goal, hand_goal, step = super().plan(obs)
        q_full = np.zeros(self.m.nq)
        q_full[:30] = obs[:30]
        palm, _ = self.ik.fk(q_full)
        if phase == CLOSE:  # keeps the reach's draw: a grasp that slips back to reach is the same segment
            return phase, goal, hand_goal, step
        # the horizontal way of the segment: palm -> approach point, or ball -> target
        way = (goal - palm)[:2] if phase == REACH else -np.asarray(obs[36:38], dtype=float)
        if phase != self._segment:
            self._draw(phase, way)
        self._segment = phase
        m, d = self.mm, float(np.linalg.norm(way))
        if phase == REACH:
            goal = goal + m["reach_arc"] * min(1.0, d / m["reach_span"]) * self._bend[REACH]
        elif palm[2] - obs[32] >= self.p["lift_z"]:  # carrying, the ball up: bend the way across
            goal = goal + min(m["carry_arc"] * d, m["carry_arc_max"]) * self._bend[CARRY]
        return phase, goal, hand_goal, step
