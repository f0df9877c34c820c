"""Scripted experts for the ManiSkill2 tasks, reading the simulator's true state.

Each expert is a small state machine over the env's own objects (``env.unwrapped``)
that returns actions in the task's control mode, as the paper uses it:

* ``StackCube-v0`` (``pd_ee_delta_pos``): above cube A, down, close, lift, over cube B,
  down onto it, open, back off.
* ``TurnFaucet-v0`` (``pd_ee_delta_pose``): fingertips beside the handle's lever, then
  along the lever tip's arc about the joint axis until the target angle is passed.
* ``PushChair-v1`` (``base_pd_joint_vel_arm_pd_joint_vel``): arms held still, the base
  driven to stand behind the chair on the line to the target, then pushing along it
  and stopping short of the target so the chair comes to rest.

The two articulated ones were written for (and their success rates are measured on) the
project's stand-in assets; :func:`expert_for` picks one by env id.
"""

from __future__ import annotations

import math

import numpy as np

from rnrdp_sim.expert_rollout import run_episode  # noqa: F401 - the experts' episode runner


def _toward(delta: np.ndarray, step_m: float, gain: float = 1.0) -> np.ndarray:
    """Normalised delta-position action (``step_m`` metres per unit) moving along ``delta``."""
    return np.clip(gain * np.asarray(delta, np.float64) / step_m, -1.0, 1.0)


def _in_ee_frame(u, delta_world: np.ndarray) -> np.ndarray:
    """A world-frame displacement in the TCP's frame (the Panda ee controllers' ``frame='ee'``)."""
    rot = u.tcp.pose.to_transformation_matrix()[:3, :3]
    return rot.T @ np.asarray(delta_world, np.float64)


class StackCubeExpert:
    """Pick cube A, place it on cube B (``pd_ee_delta_pos``: dx, dy, dz in [-1, 1] x 0.1 m, gripper)."""

    STEP_M = 0.1  # the controller's metres per unit action
    OPEN, CLOSED = 1.0, -1.0

    def __init__(self, env):
        self.env = env

    def reset(self) -> None:
        self.phase, self.count = "above_a", 0

    def _act(self, target: np.ndarray, grip: float, gain: float = 1.0) -> np.ndarray:
        u = self.env.unwrapped
        d = _in_ee_frame(u, target - u.tcp.pose.p)
        return np.hstack([_toward(d, self.STEP_M, gain), grip]).astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:  # noqa: ARG002 - the state is read from the env
        u = self.env.unwrapped
        tcp, a, b = u.tcp.pose.p, u.cubeA.pose.p, u.cubeB.pose.p
        h = float(u.box_half_size[2])
        self.count += 1
        if self.phase == "above_a":
            goal = a + [0, 0, 0.06]
            # the ee controller settles a few mm short at far reaches: xy matters, z less
            if (np.linalg.norm((goal - tcp)[:2]) < 0.006 and abs(goal[2] - tcp[2]) < 0.02) or self.count > 40:
                self.phase, self.count = "down_a", 0
            return self._act(goal, self.OPEN)
        if self.phase == "down_a":
            goal = a.copy()
            if np.linalg.norm(goal - tcp) < 0.006 or self.count > 30:
                self.phase, self.count = "grasp", 0
            return self._act(goal, self.OPEN)
        if self.phase == "grasp":
            if self.count >= 6:
                self.phase, self.count = "lift", 0
            return self._act(a, self.CLOSED)
        if self.phase == "lift":
            goal = np.array([tcp[0], tcp[1], b[2] + 2 * h + 0.06])
            if abs(goal[2] - tcp[2]) < 0.01:
                self.phase, self.count = "over_b", 0
            return self._act(goal, self.CLOSED)
        if self.phase == "over_b":
            # aim the cube, not the hand, at a point above B
            goal = tcp + (b + [0, 0, 2 * h + 0.04] - a)
            if np.linalg.norm((b - a)[:2]) < 0.004 or self.count > 60:
                self.phase, self.count = "down_b", 0
            return self._act(goal, self.CLOSED)
        if self.phase == "down_b":
            goal = tcp + (b + [0, 0, 2 * h + 0.003] - a)
            if abs(a[2] - (b[2] + 2 * h + 0.003)) < 0.004 or self.count > 30:
                self.phase, self.count = "release", 0
            return self._act(goal, self.CLOSED, gain=0.6)
        if self.phase == "release":
            if self.count >= 6:
                self.phase, self.count = "retreat", 0
            return np.array([0, 0, 0, self.OPEN], np.float32)
        return self._act(tcp + [0, 0, 0.05], self.OPEN, gain=0.5)  # retreat: straight up


class TurnFaucetExpert:
    """Push the handle's lever round its joint (``pd_ee_delta_pose``: 3 position, 3 rotation, gripper)."""

    STEP_M = 0.1
    LEAD = 0.25  # rad ahead of the lever along its arc
    SIDE = 0.03  # m the fingertips keep beside the lever, on the pushing side

    def __init__(self, env):
        self.env = env

    def reset(self) -> None:
        self.phase, self.count = "approach", 0
        u = self.env.unwrapped
        self.axis = np.asarray(u.target_joint_axis, np.float64)
        self.axis /= np.linalg.norm(self.axis)
        joint_p = u.target_joint.get_global_pose().p
        # The lever's centre of mass now.  Not the observation's target_link_pos: the env
        # computes that before it resets the joint, so without a model reload it is where
        # the lever was at the end of the previous episode.
        link = u.target_link
        link_p = np.asarray((link.pose * link.cmass_local_pose).p, np.float64)
        # The arm of the lever: from the axis to the centre of mass, perpendicular to the axis.
        arm = link_p - joint_p
        self.centre = joint_p + self.axis * float(arm @ self.axis)
        arm = arm - self.axis * float(arm @ self.axis)
        self.radius = float(np.linalg.norm(arm)) * 1.6  # nearer the tip than the centre of mass
        self.e1 = arm / max(np.linalg.norm(arm), 1e-6)
        self.e2 = np.cross(self.axis, self.e1)  # the direction of increasing joint angle
        self.angle0 = float(u.current_angle)
        # The joint may turn either way along e2 depending on the sign convention: the expert
        # pushes towards the target angle.
        self.sign = 1.0 if u.target_angle >= u.current_angle else -1.0

    def _point(self, phi: float, side: float, lift: float = 0.0) -> np.ndarray:
        """Where on the arc at lever angle ``phi`` (from the start) the fingertips go."""
        c, s = math.cos(phi), math.sin(phi)
        radial = c * self.e1 + s * self.e2
        tangent = -s * self.e1 + c * self.e2
        return self.centre + self.radius * radial - self.sign * side * tangent + self.axis * lift

    def _act(self, goal: np.ndarray, gain: float = 1.0) -> np.ndarray:
        u = self.env.unwrapped
        d = _in_ee_frame(u, goal - u.tcp.pose.p)
        return np.hstack([_toward(d, self.STEP_M, gain), np.zeros(3), -1.0]).astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:  # noqa: ARG002
        u = self.env.unwrapped
        phi = self.sign * (float(u.current_angle) - self.angle0)
        self.count += 1
        if self.phase == "approach":
            goal = self._point(phi, self.SIDE, lift=0.08)
            if np.linalg.norm(goal - u.tcp.pose.p) < 0.01 or self.count > 60:
                self.phase, self.count = "lower", 0
            return self._act(goal)
        if self.phase == "lower":
            goal = self._point(phi, self.SIDE, lift=0.0)
            if np.linalg.norm(goal - u.tcp.pose.p) < 0.008 or self.count > 40:
                self.phase, self.count = "push", 0
            return self._act(goal)
        # push: the goal runs ahead of the lever along its arc, on the pushing side
        goal = self._point(self.sign * 0 + phi + self.LEAD, self.SIDE * 0.3)
        return self._act(goal, gain=0.8)


class PushChairExpert:
    """Drive the mobile base behind the chair and push it to the target (arms still)."""

    STANDOFF = 0.75  # m from the chair's centre to the base's centre while pushing
    SLOW_AT = 0.35  # m to the target where pushing slows down
    PUSH_SPEED = 0.8  # of the base's top speed (0.5 m/s); slower pushes stalled against the casters

    def __init__(self, env):
        self.env = env
        self.act_dim = int(env.action_dim)

    def reset(self) -> None:
        self.phase, self.count = "behind", 0

    def _base_action(self, goal_xy: np.ndarray, face_xy: np.ndarray, speed: float) -> np.ndarray:
        u = self.env.unwrapped
        p = np.asarray(u.agent.base_pose.p[:2], np.float64)
        ori = float(u.agent.robot.get_qpos()[2])
        d = goal_xy - p
        # the controller takes ego-centric velocities; normalised actions span [-0.5, 0.5] m/s
        c, s = math.cos(-ori), math.sin(-ori)
        ego = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        v = np.clip(ego * 4.0, -1.0, 1.0) * speed
        want = math.atan2(face_xy[1] - p[1], face_xy[0] - p[0])
        err = (want - ori + math.pi) % (2 * math.pi) - math.pi
        w = float(np.clip(err * 2.0, -1.0, 1.0))
        a = np.zeros(self.act_dim, np.float32)
        a[:4] = [v[0], v[1], w, 0.0]  # torso height kept (lowering it tipped the stand-ins more)
        return a

    def act(self, obs: np.ndarray) -> np.ndarray:  # noqa: ARG002
        u = self.env.unwrapped
        chair = np.asarray(u.chair.pose.p[:2], np.float64)
        target = np.asarray(u.target_xy, np.float64)
        to_t = target - chair
        dist = float(np.linalg.norm(to_t))
        n = to_t / max(dist, 1e-6)
        self.count += 1
        if self.phase == "behind":
            goal = chair - n * self.STANDOFF
            p = np.asarray(u.agent.base_pose.p[:2], np.float64)
            if np.linalg.norm(goal - p) < 0.05 or self.count > 80:
                self.phase = "push"
            return self._base_action(goal, chair, 1.0)
        if dist < 0.08:
            self.phase = "stop"
        if self.phase == "stop":
            return np.zeros(self.act_dim, np.float32)
        # push: drive along the chair-to-target line, steering back onto it sideways
        p = np.asarray(u.agent.base_pose.p[:2], np.float64)
        off = p - chair
        lateral = off - n * float(off @ n)
        speed = self.PUSH_SPEED if dist > self.SLOW_AT else self.PUSH_SPEED / 2
        # off the line by more than 8 cm: get back behind the chair before pushing on
        ahead = 0.25 if np.linalg.norm(lateral) < 0.08 else 0.0
        goal = p + n * ahead - 1.5 * lateral
        return self._base_action(goal, target, speed)


_EXPERTS = {"StackCube-v0": StackCubeExpert, "TurnFaucet-v0": TurnFaucetExpert, "PushChair-v1": PushChairExpert}


def expert_for(env):
    """The scripted expert for a live :class:`~rnrdp_sim.envs.ManiSkill2Env`."""
    try:
        return _EXPERTS[env.spec.env_id](env)
    except KeyError:
        raise ValueError(f"no scripted expert for {env.spec.env_id}; there are: {', '.join(_EXPERTS)}") from None
