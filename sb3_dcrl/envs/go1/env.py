"""``Go1-v0`` and its variants: Unitree Go1 velocity-command tracking with joint-position PD control.

Timing: the policy acts at 50 Hz (:data:`CONTROL_DT` = 0.02 s); each action is held for 10
physics steps of 2 ms (500 Hz), during which MuJoCo's position servos apply
``tau = kp (q_target - q) - kd qdot`` (kp = 60, kd = 1.5 by default, clipped to the Go1 torque limits).
The action ``a`` in ``[-1, 1]^12`` sets ``q_target = q_nominal + ACTION_SCALE * a``.

The observation holds what the robot's own sensors and software know, in this order
(see :data:`OBS_SLICES`): base angular velocity (gyro, body frame, rad/s), gravity direction in the
body frame (from the IMU orientation), joint positions minus the nominal pose (rad), joint
velocities (rad/s), the previous action, the velocity command ``(vx, vy, yaw rate)`` in the heading
frame, and a 2 Hz gait clock ``(sin 2πφ, cos 2πφ)``. The base linear velocity is not observed (a
robot has no sensor for it); it enters the reward and the metrics only.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from sb3_dcrl.envs.go1.model import (
    JOINT_NAMES,
    NOMINAL_JOINT_POS,
    PD_KD,
    PD_KP,
    PHYSICS_DT,
    TERRAIN_GROUP,
    TerrainConfig,
    build_go1_model,
)

#: Policy period (s): 50 Hz.
CONTROL_DT = 0.02
#: Physics steps per policy step.
FRAME_SKIP = round(CONTROL_DT / PHYSICS_DT)
#: Half range (rad) of the joint targets around the nominal pose, per joint (hip, thigh, calf).
ACTION_SCALE = np.tile(np.array([0.4, 0.8, 0.8]), 4)
#: Frequency (Hz) of the gait clock in the observation.
GAIT_FREQUENCY = 2.0
#: Trunk height (m) above the terrain of the nominal standing pose; used for the spawn height.
NOMINAL_HEIGHT = 0.28
#: A fall: the trunk tilts more than this (rad) from upright, or its centre drops below the height (m).
FALL_TILT = np.deg2rad(60.0)
FALL_HEIGHT = 0.12

#: Layout of the 47-dim observation.
OBS_SLICES: dict[str, slice] = {
    "base_ang_vel": slice(0, 3),
    "projected_gravity": slice(3, 6),
    "joint_pos": slice(6, 18),
    "joint_vel": slice(18, 30),
    "last_action": slice(30, 42),
    "command": slice(42, 45),
    "gait_clock": slice(45, 47),
}
OBS_DIM = 47

#: Weights of the reward terms (per 50 Hz step); see :meth:`Go1Env._reward`.
REWARD_WEIGHTS: dict[str, float] = {
    "tracking_lin_vel": 1.0,
    "tracking_yaw_rate": 0.5,
    "lin_vel_z": -2.0,
    "ang_vel_xy": -0.05,
    "action_rate": -0.01,
    "torques": -2e-5,
}
#: MuJoCo warnings that come with an automatic reset of an unstable simulation.
_INSTABILITY_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)
#: Width (in (m/s)^2 and (rad/s)^2) of the exponential tracking kernels.
TRACKING_SIGMA = 0.25


class Go1Env(gym.Env[np.ndarray, np.ndarray]):
    """Unitree Go1 quadruped tracking a base velocity command, with joint-position PD control.

    One episode draws a command ``(vx, vy, yaw_rate)`` uniformly from ``command_ranges`` and
    holds it; the episode ends on a fall (tilt above 60° or trunk centre below 0.12 m above the
    terrain, a true termination) or at the time limit of the registration (1000 steps = 20 s).

    Reward per step (weights in :data:`REWARD_WEIGHTS`)::

        1.0 exp(-|v_xy - cmd_xy|² / 0.25) + 0.5 exp(-(ω_z - cmd_ωz)² / 0.25)
        - 2 v_z² - 0.05 |ω_xy|² - 0.01 |a - a_prev|² - 2e-5 |τ|²

    ``info`` of every step: ``roll``, ``pitch`` (rad), ``base_height`` (m above the terrain),
    ``base_lin_vel`` (``vx, vy`` in the heading frame, m/s), ``yaw_rate`` (rad/s), ``command``,
    ``lin_vel_error`` (``|v_xy - cmd_xy|``, m/s), ``yaw_rate_error`` (rad/s), ``x_position``,
    ``y_position``, ``forward_distance`` (distance walked along the robot's own heading since
    reset, m; backwards counts negative), ``displacement`` (straight-line distance from the start,
    m), ``path_length`` (planar distance travelled, m), ``joint_power`` (``Σ|τ q̇|``, W), ``fallen``, and the reward terms.

    :param terrain: ``"flat"``, ``"slope"`` or ``"rough"``
    :param slope_deg: inclination of the slope (uphill towards +x), degrees
    :param rough_height: maximum elevation of the rough heightfield (m)
    :param foot_friction: friction coefficient of the feet (the contact friction)
    :param payload_mass: mass of a box fixed on the trunk (kg)
    :param command_ranges: ``((vx_min, vx_max), (vy_min, vy_max), (wz_min, wz_max))`` in m/s and rad/s
    :param reset_noise_scale: half range of the uniform noise on the initial joint angles (rad)
    :param kp: stiffness of the joint-position servos (N·m/rad)
    :param kd: damping of the joint-position servos (N·m·s/rad)
    :param render_mode: ``None`` or ``"rgb_array"`` (needs an OpenGL backend: set ``MUJOCO_GL=egl``
        or ``osmesa`` before importing mujoco on a machine without a display)
    :param width: image width of ``render()``
    :param height: image height of ``render()``
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CONTROL_DT)}

    def __init__(
        self,
        terrain: str = "flat",
        slope_deg: float = 0.0,
        rough_height: float = 0.05,
        foot_friction: float = 0.8,
        payload_mass: float = 0.0,
        command_ranges: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
            (0.2, 0.6),
            (-0.1, 0.1),
            (-0.3, 0.3),
        ),
        reset_noise_scale: float = 0.05,
        kp: float = PD_KP,
        kd: float = PD_KD,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 360,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"Unsupported render_mode '{render_mode}': choose one of {self.metadata['render_modes']} or None."
            )
        ranges = np.asarray(command_ranges, dtype=np.float64)
        if ranges.shape != (3, 2) or np.any(ranges[:, 0] > ranges[:, 1]):
            raise ValueError(f"command_ranges must be three (low, high) pairs with low <= high, got {command_ranges}.")
        self.terrain = TerrainConfig(kind=terrain, slope_deg=slope_deg, rough_height=rough_height)
        self.model = build_go1_model(self.terrain, foot_friction=foot_friction, payload_mass=payload_mass, kp=kp, kd=kd)
        self.data = mujoco.MjData(self.model)
        self.command_ranges = ranges
        self.reset_noise_scale = float(reset_noise_scale)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self._renderer: mujoco.Renderer | None = None

        self._trunk_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "trunk")
        self._qpos_adr = np.array([self.model.jnt_qposadr[self.model.joint(name).id] for name in JOINT_NAMES])
        self._qvel_adr = np.array([self.model.jnt_dofadr[self.model.joint(name).id] for name in JOINT_NAMES])
        self._gyro_adr = self.model.sensor_adr[self.model.sensor("imu_gyro").id]
        self._ray_groups = np.zeros(6, dtype=np.uint8)
        self._ray_groups[TERRAIN_GROUP] = 1

        self.action_space = spaces.Box(-1.0, 1.0, shape=(12,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)

        self._command = np.zeros(3)
        self._last_action = np.zeros(12)
        self._phase0 = 0.0
        self._steps = 0
        self._start_xy = np.zeros(2)
        self._path_length = 0.0
        self._forward_distance = 0.0

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset to the nominal pose (with small joint noise) and draw a new command.

        ``options={"command": (vx, vy, wz)}`` fixes the command instead of drawing it.
        """
        super().reset(seed=seed)
        rng = self.np_random
        if self.terrain.kind == "rough":
            self._draw_heightfield(rng)
        mujoco.mj_resetData(self.model, self.data)
        qpos = self.data.qpos
        qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
        qpos[self._qpos_adr] = NOMINAL_JOINT_POS + rng.uniform(-self.reset_noise_scale, self.reset_noise_scale, 12)
        qpos[2] = 1.0
        mujoco.mj_forward(self.model, self.data)  # places the terrain geoms for the height ray
        qpos[2] = self._terrain_height(0.0, 0.0) + NOMINAL_HEIGHT
        self.data.ctrl[:] = qpos[self._qpos_adr]
        mujoco.mj_forward(self.model, self.data)

        if options is not None and "command" in options:
            command = np.asarray(options["command"], dtype=np.float64)
            if command.shape != (3,):
                raise ValueError(f"options['command'] must be (vx, vy, yaw_rate), got {options['command']!r}.")
            self._command = command
        else:
            self._command = rng.uniform(self.command_ranges[:, 0], self.command_ranges[:, 1])
        self._last_action = np.zeros(12)
        self._phase0 = float(rng.uniform())
        self._steps = 0
        self._start_xy = self.data.qpos[:2].copy()
        self._path_length = 0.0
        self._forward_distance = 0.0
        info = self._metrics(fallen=False)
        return self._observation(), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Hold the joint targets of ``action`` for :data:`FRAME_SKIP` physics steps."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(12), -1.0, 1.0)
        xy_before = self.data.qpos[:2].copy()
        self.data.ctrl[:] = NOMINAL_JOINT_POS + ACTION_SCALE * action
        unstable_before = self._instability_count()
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        # MuJoCo resets the state itself when it meets a NaN or a huge value; that must not pass as a step.
        diverged = self._instability_count() > unstable_before
        self._steps += 1
        if diverged or not np.all(np.isfinite(self.data.qpos)):
            # A diverged simulation ends the episode as a fall, with no reward, rather than passing
            # NaN or a jump back to the initial pose on to the learner.
            mujoco.mj_resetData(self.model, self.data)
            mujoco.mj_forward(self.model, self.data)
            self._last_action = action
            info = self._metrics(fallen=True)
            info.update({f"reward_{name}": 0.0 for name in REWARD_WEIGHTS})
            return self._observation(), 0.0, True, False, info
        moved = self.data.qpos[:2] - xy_before
        rotation = self._rotation()
        heading = np.array([rotation[0, 0], rotation[1, 0]])
        heading /= max(float(np.linalg.norm(heading)), 1e-9)
        self._path_length += float(np.linalg.norm(moved))
        self._forward_distance += float(moved @ heading)

        terms = self._reward_terms(action)
        reward = float(sum(REWARD_WEIGHTS[name] * value for name, value in terms.items()))
        self._last_action = action
        fallen = self._fallen()
        info = self._metrics(fallen=fallen)
        info.update({f"reward_{name}": value for name, value in terms.items()})
        return self._observation(), reward, fallen, False, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """An RGB frame from a camera that follows the trunk (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; make the env with render_mode='rgb_array'.")
            return None
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            except Exception as exc:
                raise RuntimeError(
                    "MuJoCo could not create an OpenGL context for rendering. On a machine without a display "
                    "set MUJOCO_GL=egl (or MUJOCO_GL=osmesa) before Python imports mujoco."
                ) from exc
            self._upload_heightfield()
            self._camera = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            self._camera.trackbodyid = self._trunk_id
            self._camera.distance, self._camera.azimuth, self._camera.elevation = 1.4, 135.0, -20.0
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ state
    @property
    def command(self) -> np.ndarray:
        """The current velocity command ``(vx, vy, yaw_rate)``."""
        return self._command.copy()

    @property
    def gait_phase(self) -> float:
        """Phase in ``[0, 1)`` of the gait clock."""
        return (self._phase0 + self._steps * CONTROL_DT * GAIT_FREQUENCY) % 1.0

    def _instability_count(self) -> int:
        """How often MuJoCo has met a bad position, velocity or acceleration (and reset the state)."""
        return sum(int(self.data.warning[w].number) for w in _INSTABILITY_WARNINGS)

    def _rotation(self) -> np.ndarray:
        return self.data.xmat[self._trunk_id].reshape(3, 3)

    def _heading_velocity(self) -> tuple[np.ndarray, float, float]:
        """Base (vx, vy) in the heading (yaw-only) frame, vertical velocity and yaw rate, world frame."""
        rotation = self._rotation()
        yaw = np.arctan2(rotation[1, 0], rotation[0, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        v_world = self.data.qvel[:3]
        v_heading = np.array([c * v_world[0] + s * v_world[1], -s * v_world[0] + c * v_world[1]])
        omega_world = rotation @ self.data.qvel[3:6]  # free-joint angular velocity is in the body frame
        return v_heading, float(v_world[2]), float(omega_world[2])

    def _observation(self) -> np.ndarray:
        rotation = self._rotation()
        phase = 2 * np.pi * self.gait_phase
        obs = np.concatenate(
            [
                self.data.sensordata[self._gyro_adr : self._gyro_adr + 3],
                rotation.T @ np.array([0.0, 0.0, -1.0]),
                self.data.qpos[self._qpos_adr] - NOMINAL_JOINT_POS,
                self.data.qvel[self._qvel_adr],
                self._last_action,
                self._command,
                [np.sin(phase), np.cos(phase)],
            ]
        )
        return obs.astype(np.float32)

    def _terrain_height(self, x: float, y: float) -> float:
        """Height of the terrain surface below ``(x, y)``, by a ray cast down from 2 m above the highest terrain."""
        top = 2.0 + abs(x) * np.tan(np.deg2rad(abs(self.terrain.slope_deg)))
        distance = mujoco.mj_ray(
            self.model, self.data, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), self._ray_groups, True, -1, None
        )
        return 0.0 if distance < 0 else top - distance

    def _fallen(self) -> bool:
        tilt = np.arccos(np.clip(self._rotation()[2, 2], -1.0, 1.0))
        x, y, z = self.data.qpos[:3]
        return bool(tilt > FALL_TILT or z - self._terrain_height(x, y) < FALL_HEIGHT)

    def _reward_terms(self, action: np.ndarray) -> dict[str, float]:
        v_xy, v_z, yaw_rate = self._heading_velocity()
        omega_body = self.data.qvel[3:6]
        return {
            "tracking_lin_vel": float(np.exp(-np.sum((v_xy - self._command[:2]) ** 2) / TRACKING_SIGMA)),
            "tracking_yaw_rate": float(np.exp(-((yaw_rate - self._command[2]) ** 2) / TRACKING_SIGMA)),
            "lin_vel_z": v_z**2,
            "ang_vel_xy": float(omega_body[0] ** 2 + omega_body[1] ** 2),
            "action_rate": float(np.sum((action - self._last_action) ** 2)),
            "torques": float(np.sum(self.data.actuator_force**2)),
        }

    def _metrics(self, fallen: bool) -> dict[str, Any]:
        rotation = self._rotation()
        roll = float(np.arctan2(rotation[2, 1], rotation[2, 2]))
        pitch = float(np.arcsin(np.clip(-rotation[2, 0], -1.0, 1.0)))
        v_xy, _, yaw_rate = self._heading_velocity()
        x, y, z = (float(v) for v in self.data.qpos[:3])
        return {
            "roll": roll,
            "pitch": pitch,
            "base_height": z - self._terrain_height(x, y),
            "base_lin_vel": v_xy,
            "yaw_rate": yaw_rate,
            "command": self._command.copy(),
            "lin_vel_error": float(np.linalg.norm(v_xy - self._command[:2])),
            "yaw_rate_error": float(abs(yaw_rate - self._command[2])),
            "x_position": x,
            "y_position": y,
            "forward_distance": self._forward_distance,
            "displacement": float(np.hypot(x - self._start_xy[0], y - self._start_xy[1])),
            "path_length": self._path_length,
            "joint_power": float(np.sum(np.abs(self.data.actuator_force * self.data.qvel[self._qvel_adr]))),
            "fallen": fallen,
        }

    # ------------------------------------------------------------------ terrain
    def _draw_heightfield(self, rng: np.random.Generator) -> None:
        """Draw smooth random bumps: uniform heights on a 0.4 m grid, bilinearly interpolated,
        plus 1 cm of cell noise, faded to flat within 0.5 m of the start position."""
        config = self.terrain
        n = config.hfield_cells
        coarse = max(2, round(2 * config.rough_size / 0.4) + 1)
        interp = _linear_interpolation_matrix(n, coarse)
        heights = interp @ rng.uniform(0.0, 1.0, (coarse, coarse)) @ interp.T
        heights = 0.8 * heights + 0.2 * rng.uniform(0.0, 1.0, (n, n))
        axis = np.linspace(-config.rough_size, config.rough_size, n)
        radius = np.hypot(axis[None, :], axis[:, None])
        fade = np.clip((radius - 0.5) / 0.5, 0.0, 1.0)
        heights = fade * heights  # start area at elevation 0
        self.model.hfield_data[:] = heights.reshape(-1)
        self._upload_heightfield()

    def _upload_heightfield(self) -> None:
        # The renderer keeps its own copy of the heightfield on the GPU.
        if self._renderer is not None and self.model.nhfield > 0:
            context = getattr(self._renderer, "_mjr_context", None)
            if context is not None:
                mujoco.mjr_uploadHField(self.model, context, 0)


def _linear_interpolation_matrix(n_fine: int, n_coarse: int) -> np.ndarray:
    """``(n_fine, n_coarse)`` matrix of linear interpolation weights between two uniform grids on [0, 1]."""
    fine = np.linspace(0.0, n_coarse - 1, n_fine)
    low = np.clip(np.floor(fine).astype(int), 0, n_coarse - 2)
    weight = fine - low
    matrix = np.zeros((n_fine, n_coarse))
    matrix[np.arange(n_fine), low] = 1.0 - weight
    matrix[np.arange(n_fine), low + 1] = weight
    return matrix
