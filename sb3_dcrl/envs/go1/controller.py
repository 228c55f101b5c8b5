"""A scripted trot for the Go1: a gait generator, leg inverse kinematics and the env's PD servos.

This plays the part of the robot's stock controller that collects the offline data. It reads
only the observation (command, gait clock, gravity direction), so it is a Markov policy of the
observation, as an offline learner needs:

1. **Gait generator.** Diagonal legs (FL+RR, FR+RL) alternate, half a cycle apart, at the
   env's 2 Hz gait clock with a duty factor of 0.5. During stance a foot moves backwards, in
   the body frame, by the stride ``v · T_stance`` (the velocity of that leg's hip under the
   command, so yaw commands give different strides per leg); during swing it moves forwards
   along a smooth (cosine) path and lifts by :attr:`TrotController.step_height`.
2. **Attitude feedback.** Stance-foot heights are shifted by the body roll and pitch
   (from the gravity direction) times a gain, which levels the trunk.
3. **Inverse kinematics** of each 3-joint leg (abduction, hip, knee) gives joint targets,
   which become actions ``(q_target - q_nominal) / ACTION_SCALE``, clipped to [-1, 1].

Dataset quality comes from two documented knobs: Gaussian action noise ``noise_std`` (in action
units, added after the controller, then clipped) and ``speed_gain`` (the fraction of the
commanded velocity the gait aims at; 1 for the expert).
"""

from __future__ import annotations

import numpy as np

from sb3_dcrl.envs.go1.env import ACTION_SCALE, GAIT_FREQUENCY, OBS_DIM, OBS_SLICES
from sb3_dcrl.envs.go1.model import NOMINAL_JOINT_POS, PD_KP

#: Mass of the Go1 model (kg), for the controller's weight feedforward.
ROBOT_MASS = 12.74

#: Hip (abduction joint) positions in the trunk frame (m), legs FL, FR, RL, RR (from go1.xml).
HIP_POSITIONS = np.array([[0.1881, 0.04675, 0.0], [0.1881, -0.04675, 0.0], [-0.1881, 0.04675, 0.0], [-0.1881, -0.04675, 0.0]])
#: Lateral offset of the thigh joint from the abduction axis (m); + for left legs.
THIGH_OFFSET = 0.08
#: Thigh and calf lengths (m).
THIGH_LENGTH = 0.213
CALF_LENGTH = 0.213
#: Side sign of each leg (left +1, right -1).
LEG_SIDE = np.array([1.0, -1.0, 1.0, -1.0])
#: Gait phase offsets of the legs: a trot, diagonal pairs in phase.
TROT_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0])


def leg_forward_kinematics(joint_pos: np.ndarray) -> np.ndarray:
    """Foot centres ``(4, 3)`` in the hip frames (trunk-aligned axes, origin at the abduction joint).

    :param joint_pos: ``(12,)`` joint angles, legs FL, FR, RL, RR, each (abduction, hip, knee)
    """
    q = np.asarray(joint_pos, dtype=np.float64).reshape(4, 3)
    q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
    x = -THIGH_LENGTH * np.sin(q1) - CALF_LENGTH * np.sin(q1 + q2)
    z_leg = -THIGH_LENGTH * np.cos(q1) - CALF_LENGTH * np.cos(q1 + q2)
    d = LEG_SIDE * THIGH_OFFSET
    # Abduction is a rotation about x of the point (x, d, z_leg).
    y = d * np.cos(q0) - z_leg * np.sin(q0)
    z = d * np.sin(q0) + z_leg * np.cos(q0)
    return np.stack([x, y, z], axis=1)


def leg_jacobians(joint_pos: np.ndarray) -> np.ndarray:
    """Foot-position Jacobians ``(4, 3, 3)`` (d foot / d joint, per leg) of :func:`leg_forward_kinematics`."""
    q = np.asarray(joint_pos, dtype=np.float64).reshape(4, 3)
    q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
    s0, c0 = np.sin(q0), np.cos(q0)
    x = -THIGH_LENGTH * np.sin(q1) - CALF_LENGTH * np.sin(q1 + q2)
    z_leg = -THIGH_LENGTH * np.cos(q1) - CALF_LENGTH * np.cos(q1 + q2)
    y = LEG_SIDE * THIGH_OFFSET * c0 - z_leg * s0
    z = LEG_SIDE * THIGH_OFFSET * s0 + z_leg * c0
    dx = np.stack([np.zeros(4), z_leg, -CALF_LENGTH * np.cos(q1 + q2)], axis=1)
    dz_leg = np.stack([np.zeros(4), -x, CALF_LENGTH * np.sin(q1 + q2)], axis=1)
    dy = -s0[:, None] * dz_leg
    dy[:, 0] = -z
    dz = c0[:, None] * dz_leg
    dz[:, 0] = y
    return np.stack([dx, dy, dz], axis=1)


def leg_inverse_kinematics(foot_pos: np.ndarray) -> np.ndarray:
    """Joint angles ``(12,)`` that put the feet at ``foot_pos`` ``(4, 3)`` in the hip frames (knees backwards).

    Unreachable targets are pulled onto the reachable sphere, so the result is always finite.
    """
    p = np.asarray(foot_pos, dtype=np.float64).reshape(4, 3)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    d = LEG_SIDE * THIGH_OFFSET
    r_yz = np.maximum(np.hypot(y, z), THIGH_OFFSET + 1e-6)
    leg = np.sqrt(r_yz**2 - THIGH_OFFSET**2)  # leg length in the leg plane, below the thigh joint
    q0 = np.arctan2(y, -z) - np.arctan2(d, leg)
    reach = np.clip(np.hypot(x, leg), 0.05, THIGH_LENGTH + CALF_LENGTH - 1e-6)
    cos_knee = (reach**2 - THIGH_LENGTH**2 - CALF_LENGTH**2) / (2 * THIGH_LENGTH * CALF_LENGTH)
    q2 = -np.arccos(np.clip(cos_knee, -1.0, 1.0))
    q1 = np.arctan2(-x, leg) - np.arctan2(CALF_LENGTH * np.sin(q2), THIGH_LENGTH + CALF_LENGTH * np.cos(q2))
    return np.stack([q0, q1, q2], axis=1).reshape(12)


class TrotController:
    """Scripted trot with an SB3-style ``predict``; see the module docstring for the method.

    :param noise_std: std of the Gaussian noise added to the action (action units, before clipping)
    :param speed_gain: fraction of the commanded velocity that the gait aims at
    :param step_height: swing foot lift (m)
    :param body_height: trunk height above the feet during stance (m)
    :param attitude_gain: foot height correction per radian of roll / pitch (m/rad)
    :param stride_gain: stride per commanded stride (> 1 makes up for the feet lagging their targets)
    :param feedforward_gain: fraction of the weight feed-forward applied to stance legs
    :param placement_gain: Raibert foot-placement gain (s): landing offset per m/s of hip velocity error
    :param yaw_gain: extra factor on the yaw-rate part of the stride
    :param kp: servo stiffness the weight feed-forward assumes (the env's ``kp``)
    :param seed: seed of the noise generator
    """

    def __init__(
        self,
        noise_std: float = 0.0,
        speed_gain: float = 1.0,
        step_height: float = 0.08,
        body_height: float = 0.27,
        attitude_gain: float = 0.1,
        stride_gain: float = 1.5,
        feedforward_gain: float = 1.0,
        placement_gain: float = 0.05,
        yaw_gain: float = 2.0,
        kp: float = PD_KP,
        seed: int | None = None,
    ) -> None:
        if noise_std < 0:
            raise ValueError(f"noise_std must be non-negative, got {noise_std}.")
        self.noise_std = float(noise_std)
        self.speed_gain = float(speed_gain)
        self.step_height = float(step_height)
        self.body_height = float(body_height)
        self.attitude_gain = float(attitude_gain)
        self.stride_gain = float(stride_gain)
        self.feedforward_gain = float(feedforward_gain)
        self.placement_gain = float(placement_gain)
        self.yaw_gain = float(yaw_gain)
        self.kp = float(kp)
        self.rng = np.random.default_rng(seed)

    def seed(self, seed: int | None) -> None:
        """Reseed the action noise."""
        self.rng = np.random.default_rng(seed)

    @staticmethod
    def _leg_phases(obs: np.ndarray) -> np.ndarray:
        sin_phase, cos_phase = obs[OBS_SLICES["gait_clock"]]
        phase = (np.arctan2(sin_phase, cos_phase) / (2 * np.pi)) % 1.0
        return (phase + TROT_OFFSETS) % 1.0

    def _in_stance(self, obs: np.ndarray) -> np.ndarray:
        return self._leg_phases(obs) < 0.5

    @staticmethod
    def estimate_velocity(obs: np.ndarray, stance: np.ndarray) -> np.ndarray:
        """Leg odometry: the base velocity ``(vx, vy)`` in the body frame from the observation.

        A stance foot does not move in the world, so ``v = -(ω × r + ṙ)`` with ``r`` the foot
        position in the body frame; the estimate averages the legs in stance.
        """
        q = obs[OBS_SLICES["joint_pos"]] + NOMINAL_JOINT_POS
        qdot = obs[OBS_SLICES["joint_vel"]]
        omega = obs[OBS_SLICES["base_ang_vel"]]
        feet = leg_forward_kinematics(q) + HIP_POSITIONS
        feet_vel = np.einsum("lij,lj->li", leg_jacobians(q), qdot.reshape(4, 3))
        base_vel = -(np.cross(omega, feet) + feet_vel)
        legs = stance if np.any(stance) else np.ones(4, dtype=bool)
        return base_vel[legs, :2].mean(axis=0)

    def foot_targets(self, obs: np.ndarray) -> np.ndarray:
        """Foot targets ``(4, 3)`` in the hip frames for one observation."""
        command = obs[OBS_SLICES["command"]] * self.speed_gain
        leg_phase = self._leg_phases(obs)
        in_stance = leg_phase < 0.5
        stance_time = 0.5 / GAIT_FREQUENCY
        # Hip velocity in the body frame for the command (v + ω × r), scaled to a stride.
        yaw = self.yaw_gain * command[2]
        hip_vel = np.stack([command[0] - yaw * HIP_POSITIONS[:, 1], command[1] + yaw * HIP_POSITIONS[:, 0]], axis=1)
        stride = self.stride_gain * hip_vel * stance_time
        # Raibert's foot placement: land ahead of the nominal point in proportion to the velocity
        # error of the hip (base velocity from leg odometry, yaw rate from the gyro).
        base_error = self.estimate_velocity(obs, in_stance) - command[:2]
        yaw_error = obs[OBS_SLICES["base_ang_vel"]][2] - command[2]
        hip_error = base_error + yaw_error * np.stack([-HIP_POSITIONS[:, 1], HIP_POSITIONS[:, 0]], axis=1)
        landing = stride / 2 + np.clip(self.placement_gain * hip_error, -0.1, 0.1)

        # Stance: the foot moves linearly from +stride/2 to -stride/2. Swing: from -stride/2 to the landing point.
        s_stance = leg_phase / 0.5
        s_swing = np.clip((leg_phase - 0.5) / 0.5, 0.0, 1.0)
        blend = 0.5 * (1 - np.cos(np.pi * s_swing))
        planar = np.where(
            in_stance[:, None], (0.5 - s_stance)[:, None] * stride, -stride / 2 + blend[:, None] * (landing + stride / 2)
        )
        lift = np.where(in_stance, 0.0, self.step_height * np.sin(np.pi * s_swing))

        gravity = obs[OBS_SLICES["projected_gravity"]]
        roll = np.arctan2(-gravity[1], -gravity[2])
        pitch = np.arctan2(gravity[0], -gravity[2])
        # A trunk pitched nose-down (pitch > 0) needs longer front legs; rolled left side up (roll > 0), longer right legs.
        level = self.attitude_gain * (pitch * np.sign(HIP_POSITIONS[:, 0]) - roll * LEG_SIDE)

        feet = np.zeros((4, 3))
        feet[:, 0] = planar[:, 0]
        feet[:, 1] = LEG_SIDE * THIGH_OFFSET + planar[:, 1]
        feet[:, 2] = -self.body_height - level + lift
        return feet

    def action(self, obs: np.ndarray) -> np.ndarray:
        """The noiseless action ``(12,)`` for one observation."""
        feet = self.foot_targets(obs)
        joint_targets = leg_inverse_kinematics(feet)
        # Gravity feedforward through the servo targets: a stance leg must carry its share of the
        # weight, tau = -J^T F with F the upward ground force, and the PD servo only produces tau
        # with an error of tau / kp, so the target is moved ahead by that error.
        stance = self._in_stance(obs)
        force = np.zeros((4, 3))
        force[stance, 2] = ROBOT_MASS * 9.81 / max(int(stance.sum()), 1)
        jacobian = leg_jacobians(joint_targets)
        tau = -np.einsum("lij,li->lj", jacobian, force).reshape(12)
        joint_targets = joint_targets + self.feedforward_gain * tau / self.kp
        return np.clip((joint_targets - NOMINAL_JOINT_POS) / ACTION_SCALE, -1.0, 1.0).astype(np.float32)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3-style prediction for one observation ``(47,)`` or a batch ``(n, 47)``.

        ``deterministic=True`` leaves out the action noise.
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape[-1] != OBS_DIM or obs.ndim > 2:
            raise ValueError(f"TrotController expects observations of shape ({OBS_DIM},) or (n, {OBS_DIM}), got {obs.shape}.")
        batch = obs.reshape(-1, OBS_DIM)
        actions = np.stack([self.action(o) for o in batch])
        if self.noise_std > 0 and not deterministic:
            actions = np.clip(actions + self.rng.normal(0.0, self.noise_std, actions.shape), -1.0, 1.0).astype(np.float32)
        return (actions[0] if obs.ndim == 1 else actions), state
