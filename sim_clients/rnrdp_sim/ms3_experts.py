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


_EXPERTS = {"RollBall-v1": RollBallExpert}


def expert_for(env_id: str, env=None):
    """The scripted expert for a ManiSkill3 env id."""
    try:
        return _EXPERTS[env_id](env)
    except KeyError:
        raise ValueError(f"no scripted expert for {env_id!r}; there are: {', '.join(_EXPERTS)}") from None
