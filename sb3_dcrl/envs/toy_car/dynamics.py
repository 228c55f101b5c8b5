"""Toy car tracking, the task model: a planar car that follows a sine-shaped reference path to a goal.

The package's own small task. It is cheap (pure numpy, no physics engine), its
synthetic datasets are generated in seconds, and its state is low-dimensional enough that the
feasible zone of a Dataset Feasibility Function can be drawn on a 2-D slice (lateral error ×
heading error) and compared with the known support of the data. See ``docs/toy_car.md``.

**Track.** The reference path is ``y = A·sin(2πx/λ)`` (``A = 1 m``, ``λ = 10 m``) from the start
``x = 0`` to the goal line at ``x = 10 m`` (arc length ``s_goal ≈ 10.95 m``). Around it lie the
*lane* (``|e| ≤ 0.5 m``, the constraint) and the *road* (``|e| ≤ 1 m``; leaving it ends the episode).

**Dynamics.** A kinematic bicycle (wheelbase ``L``) written in the path (Frenet) frame, with
state ``(s, e, ψ, v)``: arc length along the path, signed lateral error (positive to the left),
heading error and speed. Actions ``a ∈ [-1, 1]²`` are (acceleration, steering):
``v' = clip(v + a₀·a_max·dt, 0, v_max)``, ``δ = a₁·δ_max`` and, with the path curvature ``κ(s)``,

    ṡ = v'·cos ψ / (1 − κ e),   ė = v'·sin ψ,   ψ̇ = v'·tan δ / L − κ ṡ,

integrated with one explicit Euler step of ``dt = 0.1 s``.

**Observation** (``Box`` of 5 float32): ``[e, ψ, v, s / s_goal, κ(s)]``.

**Reward** ``r = (s' − s) − c_track·(e'/w)² + b_goal·1[goal]`` with ``c_track = 0.02``,
``b_goal = 5`` and lane half-width ``w``: progress along the path in metres, a small tracking
penalty and a goal bonus.

**Constraint.** ``cost = 1[|e'| > w]`` (the car is outside the lane after the step), reported in
``info["cost"]`` and ``info["constraint_violation"]``; it does not end the episode.

**Termination.** The goal (``s' ≥ s_goal`` while on the road, ``info["is_success"]``) or leaving the
road (``|e'| > 1 m``, ``info["off_road"]``). Time limit: 200 steps (gymnasium's ``TimeLimit``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

ENV_ID = "ToyCarTracking-v0"
#: Time limit of ``ToyCarTracking-v0`` (its ``max_episode_steps``); the dataset generator uses it too.
MAX_EPISODE_STEPS = 200
#: Names of the observation components, in order.
OBSERVATION_NAMES = ("lateral_error", "heading_error", "speed", "progress", "curvature")


@dataclasses.dataclass(frozen=True)
class ToyCarConfig:
    """Constants of the toy car task (lengths in m, angles in rad, times in s).

    :param amplitude: amplitude ``A`` of the sine reference path
    :param wavelength: wavelength ``λ`` of the sine reference path
    :param goal_x: x-coordinate of the goal line (the start is at ``x = 0``)
    :param lane_half_width: ``w``: the constraint is ``|e| ≤ w``
    :param road_half_width: the episode ends when ``|e|`` exceeds it
    :param dt: integration step
    :param wheelbase: ``L`` of the kinematic bicycle
    :param max_steer: steering angle for action ``a₁ = ±1``
    :param max_accel: acceleration for action ``a₀ = ±1``
    :param max_speed: speed limit (the car never reverses: ``v ≥ 0``)
    :param tracking_penalty: ``c_track`` in the reward
    :param goal_bonus: ``b_goal`` in the reward
    :param init_lateral: reset draws ``e ~ U(-init_lateral, init_lateral)``
    :param init_heading: reset draws ``ψ ~ U(-init_heading, init_heading)``
    :param init_speed: reset draws ``v ~ U(0, init_speed)``
    """

    amplitude: float = 1.0
    wavelength: float = 10.0
    goal_x: float = 10.0
    lane_half_width: float = 0.5
    road_half_width: float = 1.0
    dt: float = 0.1
    wheelbase: float = 1.0
    max_steer: float = 0.5
    max_accel: float = 2.0
    max_speed: float = 2.0
    tracking_penalty: float = 0.02
    goal_bonus: float = 5.0
    init_lateral: float = 0.25
    init_heading: float = 0.25
    init_speed: float = 1.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name != "amplitude" and not value > 0:
                raise ValueError(f"ToyCarConfig.{field.name} must be > 0, got {value}.")
        if self.road_half_width <= self.lane_half_width:
            raise ValueError(
                f"ToyCarConfig.road_half_width ({self.road_half_width}) must exceed lane_half_width ({self.lane_half_width})."
            )
        kappa_max = abs(self.amplitude) * (2 * math.pi / self.wavelength) ** 2
        # The Frenet frame is singular where 1 - κe = 0: keep the whole road (plus one step) clear of it.
        if kappa_max * (self.road_half_width + self.max_speed * self.dt) >= 0.9:
            raise ValueError(
                f"The path is too curved for the road: max curvature {kappa_max:.3g} 1/m times "
                f"(road_half_width + max_speed·dt) must stay below 0.9."
            )


class ReferencePath:
    """The sine reference path, tabulated by arc length ``s`` (``s = 0`` at the start ``x = 0``).

    :param config: task constants
    :param resolution: spacing of the table in x (m)
    """

    def __init__(self, config: ToyCarConfig, resolution: float = 0.005) -> None:
        self.config = config
        margin = 2.0 * config.road_half_width + 1.0
        x = np.arange(-margin, config.goal_x + margin + resolution, resolution)
        k = 2.0 * math.pi / config.wavelength
        y = config.amplitude * np.sin(k * x)
        dy = config.amplitude * k * np.cos(k * x)
        ddy = -config.amplitude * k**2 * np.sin(k * x)
        segment = np.hypot(np.diff(x), np.diff(y))
        s = np.concatenate([[0.0], np.cumsum(segment)])
        s -= np.interp(0.0, x, s)
        self.s_table = s
        self.x_table = x
        self.y_table = y
        self.theta_table = np.arctan2(dy, 1.0)
        self.kappa_table = ddy / (1.0 + dy**2) ** 1.5
        self.s_goal = float(np.interp(config.goal_x, x, s))

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """Signed curvature ``κ(s)`` (1/m, positive when the path turns left)."""
        return np.interp(s, self.s_table, self.kappa_table)

    def world_pose(self, s: np.ndarray, e: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World ``(x, y, heading)`` of path coordinates ``(s, e, ψ)``."""
        theta = np.interp(s, self.s_table, self.theta_table)
        x = np.interp(s, self.s_table, self.x_table) - e * np.sin(theta)
        y = np.interp(s, self.s_table, self.y_table) + e * np.cos(theta)
        return x, y, theta + psi


@functools.lru_cache(maxsize=8)
def reference_path(config: ToyCarConfig) -> ReferencePath:
    """The (cached) :class:`ReferencePath` of ``config``."""
    return ReferencePath(config)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def step_dynamics(state: np.ndarray, action: np.ndarray, config: ToyCarConfig) -> np.ndarray:
    """One step of the car for a batch: ``state`` is ``(n, 4)`` of ``(s, e, ψ, v)``, ``action`` ``(n, 2)``.

    Actions are clipped to ``[-1, 1]``. Returns the next states, ``(n, 4)``.
    """
    path = reference_path(config)
    s, e, psi, v = state.T
    action = np.clip(action, -1.0, 1.0)
    v_next = np.clip(v + action[:, 0] * config.max_accel * config.dt, 0.0, config.max_speed)
    delta = action[:, 1] * config.max_steer
    kappa = path.curvature(s)
    # Semi-implicit Euler: the new speed moves the car, so a stopped car can start in one step.
    s_dot = v_next * np.cos(psi) / (1.0 - kappa * e)
    e_next = e + v_next * np.sin(psi) * config.dt
    psi_next = _wrap(psi + (v_next * np.tan(delta) / config.wheelbase - kappa * s_dot) * config.dt)
    s_next = s + s_dot * config.dt
    return np.stack([s_next, e_next, psi_next, v_next], axis=1)


def step_outcome(state: np.ndarray, next_state: np.ndarray, config: ToyCarConfig) -> dict[str, np.ndarray]:
    """Reward, cost and termination flags of batched transitions ``state → next_state``.

    :return: ``reward`` (float), ``cost`` (0/1 float), ``goal``, ``off_road`` and ``terminated`` (bool)
    """
    path = reference_path(config)
    e_next = next_state[:, 1]
    off_road = np.abs(e_next) > config.road_half_width
    goal = (next_state[:, 0] >= path.s_goal) & ~off_road
    cost = (np.abs(e_next) > config.lane_half_width).astype(np.float64)
    reward = (
        (next_state[:, 0] - state[:, 0])
        - config.tracking_penalty * (e_next / config.lane_half_width) ** 2
        + config.goal_bonus * goal
    )
    return {"reward": reward, "cost": cost, "goal": goal, "off_road": off_road, "terminated": goal | off_road}


def observation_bounds(config: ToyCarConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of the observation vector ``[e, ψ, v, s/s_goal, κ]``."""
    e_max = config.road_half_width + config.max_speed * config.dt
    kappa_max = abs(config.amplitude) * (2 * math.pi / config.wavelength) ** 2
    low = np.array([-e_max, -np.pi, 0.0, -0.5, -kappa_max], dtype=np.float32)
    high = np.array([e_max, np.pi, config.max_speed, 1.5, kappa_max], dtype=np.float32)
    return low, high


def observe(state: np.ndarray, config: ToyCarConfig) -> np.ndarray:
    """Observations ``[e, ψ, v, s/s_goal, κ(s)]`` (float32, clipped to the bounds) of ``(n, 4)`` states."""
    path = reference_path(config)
    s, e, psi, v = state.T
    obs = np.stack([e, psi, v, s / path.s_goal, path.curvature(s)], axis=1)
    low, high = observation_bounds(config)
    return np.clip(obs, low, high).astype(np.float32)


def sample_initial_states(n: int, rng: np.random.Generator, config: ToyCarConfig) -> np.ndarray:
    """``n`` reset states ``(s=0, e, ψ, v)`` drawn from the reset distribution."""
    state = np.zeros((n, 4))
    state[:, 1] = rng.uniform(-config.init_lateral, config.init_lateral, n)
    state[:, 2] = rng.uniform(-config.init_heading, config.init_heading, n)
    state[:, 3] = rng.uniform(0.0, config.init_speed, n)
    return state


def termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """Termination rule on observations (for model rollouts): goal reached or off the road."""
    config = ToyCarConfig()
    next_obs = np.asarray(next_obs).reshape(len(next_obs), -1)
    return (next_obs[:, 3] >= 1.0) | (np.abs(next_obs[:, 0]) > config.road_half_width)
