"""Toy car tracking: a planar car that follows a sine-shaped reference path to a goal.

The package's own small task (DESIGN.md §6). It is cheap (pure numpy, no physics engine), its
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

import argparse
import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_dcrl.datasets.offline import OfflineDataset
from sb3_dcrl.datasets.registry import register_dataset

ENV_ID = "ToyCarTracking-v0"
#: Time limit of ``ToyCarTracking-v0`` (its ``max_episode_steps``); the dataset generator uses it too.
MAX_EPISODE_STEPS = 200
#: Size of the registered ``toycar-p*`` datasets (transitions); they are generated with seed 0.
DEFAULT_DATASET_SIZE = 50_000
#: Positive fractions (in percent) of the registered dataset names.
REGISTERED_FRACTIONS = (10, 30, 50, 70, 90)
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
def _path(config: ToyCarConfig) -> ReferencePath:
    return ReferencePath(config)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def step_dynamics(state: np.ndarray, action: np.ndarray, config: ToyCarConfig) -> np.ndarray:
    """One step of the car for a batch: ``state`` is ``(n, 4)`` of ``(s, e, ψ, v)``, ``action`` ``(n, 2)``.

    Actions are clipped to ``[-1, 1]``. Returns the next states, ``(n, 4)``.
    """
    path = _path(config)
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
    path = _path(config)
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
    path = _path(config)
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


def scripted_action(
    observations: np.ndarray,
    target_speed: float | np.ndarray = 1.5,
    steer_bias: float | np.ndarray = 0.0,
    gain_scale: float | np.ndarray = 1.0,
    config: ToyCarConfig | None = None,
) -> np.ndarray:
    """The scripted tracker: Stanley steering with curvature feed-forward and a P speed controller.

    Works on observations alone, so it can drive :class:`ToyCarTrackingEnv` directly.
    ``δ = atan(L·κ) − g·(ψ + atan(1.5·e / (v + 0.5)))`` and ``a₀ = target_speed − v``, in action
    units and clipped to ``[-1, 1]``. With the defaults it is the *expert* of the reference returns.

    :param observations: ``(n, 5)`` or ``(5,)`` observations
    :param target_speed: speed the controller holds (m/s), scalar or per row
    :param steer_bias: constant added to the steering action (makes the car drift), scalar or per row
    :param gain_scale: ``g``, multiplies the feedback gains (``< 1`` tracks loosely), scalar or per row
    :param config: task constants
    :return: actions, same leading shape as ``observations``
    """
    config = config or ToyCarConfig()
    obs = np.asarray(observations, dtype=np.float64)
    single = obs.ndim == 1
    obs = np.atleast_2d(obs)
    if obs.shape[1] != len(OBSERVATION_NAMES):
        raise ValueError(f"scripted_action() expects observations of dimension {len(OBSERVATION_NAMES)}, got {obs.shape}.")
    e, psi, v, _, kappa = obs.T
    delta = np.arctan(config.wheelbase * kappa) - gain_scale * (psi + np.arctan(1.5 * e / (v + 0.5)))
    action = np.stack([np.asarray(target_speed) - v, delta / config.max_steer + steer_bias], axis=1)
    action = np.clip(action, -1.0, 1.0).astype(np.float32)
    return action[0] if single else action


class ToyCarTrackingEnv(gym.Env):
    """A planar car that tracks a sine reference path to a goal, under a lane constraint.

    Dynamics, observation, reward, constraint and termination are described in the module
    docstring and ``docs/toy_car.md``. The ``info`` dict of every step holds ``cost`` (0 or 1),
    ``constraint_violation`` (``cost == 1``), ``tracking_error`` (``|e|``, m), ``heading_error``,
    ``progress`` (``s / s_goal``), ``is_success`` (goal reached) and ``off_road``.

    ``reset(options={"state": (s, e, psi, v)})`` places the car at a given path-frame state.

    :param render_mode: ``None`` or ``"rgb_array"``
    :param config: task constants (defaults: :class:`ToyCarConfig`)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, config: ToyCarConfig | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"Unsupported render_mode {render_mode!r}; use one of {self.metadata['render_modes']} or None.")
        self.render_mode = render_mode
        self.config = config or ToyCarConfig()
        self.path = _path(self.config)
        low, high = observation_bounds(self.config)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._state = np.zeros(4)
        self._trail: list[tuple[float, float]] = []
        self._renderer: TrackRenderer | None = None
        self._last_cost = 0.0

    @property
    def state(self) -> np.ndarray:
        """The path-frame state ``(s, e, ψ, v)`` (a copy)."""
        return self._state.copy()

    def _info(self, outcome: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
        s, e, psi, _ = self._state
        cost = float(outcome["cost"][0]) if outcome is not None else float(abs(e) > self.config.lane_half_width)
        return {
            "cost": cost,
            "constraint_violation": bool(cost > 0),
            "tracking_error": float(abs(e)),
            "heading_error": float(psi),
            "progress": float(s / self.path.s_goal),
            "is_success": bool(outcome["goal"][0]) if outcome is not None else False,
            "off_road": bool(outcome["off_road"][0]) if outcome is not None else False,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options is not None and "state" in options:
            state = np.asarray(options["state"], dtype=np.float64).reshape(-1)
            if state.shape != (4,) or not np.all(np.isfinite(state)):
                raise ValueError(f"options['state'] must be 4 finite numbers (s, e, psi, v), got {options['state']!r}.")
            self._state = state.copy()
        else:
            self._state = sample_initial_states(1, self.np_random, self.config)[0]
        self._trail = [self._xy()]
        obs = observe(self._state[None], self.config)[0]
        return obs, self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64).reshape(1, -1)
        if action.shape != (1, 2):
            raise ValueError(f"ToyCarTrackingEnv expects an action of shape (2,), got {np.shape(action)}.")
        state = self._state[None]
        next_state = step_dynamics(state, action, self.config)
        outcome = step_outcome(state, next_state, self.config)
        self._state = next_state[0]
        self._trail.append(self._xy())
        obs = observe(next_state, self.config)[0]
        return obs, float(outcome["reward"][0]), bool(outcome["terminated"][0]), False, self._info(outcome)

    def _xy(self) -> tuple[float, float]:
        s, e, psi, _ = self._state
        x, y, _ = self.path.world_pose(np.array([s]), np.array([e]), np.array([psi]))
        return float(x[0]), float(y[0])

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode is None:
            gym.logger.warn('Calling render() without a render mode; create the env with render_mode="rgb_array".')
            return None
        if self._renderer is None:
            self._renderer = TrackRenderer(self.config)
        s, e, psi, _ = self._state
        violating = abs(e) > self.config.lane_half_width
        return self._renderer.draw(
            trails=[(np.asarray(self._trail), (40, 90, 200))], car=(s, e, psi), car_color=(220, 40, 40) if violating else None
        )


# ---------------------------------------------------------------------------------------------- rendering
class TrackRenderer:
    """Draws the track (road, lane, reference path, start and goal), trails and the car with PIL.

    :param config: task constants
    :param pixels_per_metre: scale of the picture
    :param supersample: drawn this many times larger, then downsampled (anti-aliasing)
    """

    def __init__(self, config: ToyCarConfig, pixels_per_metre: float = 50.0, supersample: int = 3) -> None:
        self.config = config
        self.path = _path(config)
        self.scale = pixels_per_metre * supersample
        self.supersample = supersample
        margin = config.road_half_width + 0.5
        self.x_min, self.x_max = -1.0, config.goal_x + 1.0
        self.y_min, self.y_max = -abs(config.amplitude) - margin, abs(config.amplitude) + margin
        self.size = (round((self.x_max - self.x_min) * pixels_per_metre), round((self.y_max - self.y_min) * pixels_per_metre))

    def _px(self, x: np.ndarray, y: np.ndarray) -> list[tuple[float, float]]:
        u = (np.asarray(x) - self.x_min) * self.scale
        w = (self.y_max - np.asarray(y)) * self.scale
        return list(zip(u.tolist(), w.tolist(), strict=True))

    def _edge(self, offset: float, s_from: float, s_to: float) -> list[tuple[float, float]]:
        s = np.linspace(s_from, s_to, 400)
        x, y, _ = self.path.world_pose(s, np.full_like(s, offset), np.zeros_like(s))
        return self._px(x, y)

    def draw(
        self,
        trails: Sequence[tuple[np.ndarray, tuple[int, int, int]]] = (),
        car: tuple[float, float, float] | None = None,
        car_color: tuple[int, int, int] | None = None,
        legend: Sequence[tuple[str, tuple[int, int, int]]] = (),
    ) -> np.ndarray:
        """The picture as an ``(H, W, 3)`` uint8 array.

        :param trails: ``(xy, rgb)`` pairs, ``xy`` an ``(n, 2)`` array of world positions
        :param car: path-frame pose ``(s, e, ψ)`` of the car to draw, if any
        :param car_color: colour of the car (default blue)
        :param legend: ``(text, rgb)`` entries written in the top-left corner
        """
        from PIL import Image, ImageDraw, ImageFont

        cfg = self.config
        big = (self.size[0] * self.supersample, self.size[1] * self.supersample)
        image = Image.new("RGB", big, (122, 168, 96))
        draw = ImageDraw.Draw(image)
        x_lo = float(np.interp(self.x_min, self.path.x_table, self.path.s_table))
        x_hi = float(np.interp(self.x_max, self.path.x_table, self.path.s_table))
        road = self._edge(cfg.road_half_width, x_lo, x_hi) + self._edge(-cfg.road_half_width, x_hi, x_lo)
        draw.polygon(road, fill=(150, 150, 150))
        lane = self._edge(cfg.lane_half_width, x_lo, x_hi) + self._edge(-cfg.lane_half_width, x_hi, x_lo)
        draw.polygon(lane, fill=(95, 95, 95))
        width = max(1, self.supersample)
        for offset in (cfg.lane_half_width, -cfg.lane_half_width):
            draw.line(self._edge(offset, x_lo, x_hi), fill=(245, 245, 245), width=width)
        for offset in (cfg.road_half_width, -cfg.road_half_width):
            draw.line(self._edge(offset, x_lo, x_hi), fill=(60, 60, 60), width=width)
        centre = self._edge(0.0, x_lo, x_hi)
        for i in range(0, len(centre) - 1, 8):  # dashed centre line
            draw.line(centre[i : i + 4], fill=(240, 200, 40), width=width)
        for s_line, color in ((0.0, (255, 255, 255)), (self.path.s_goal, (230, 40, 160))):
            xs, ys, _ = self.path.world_pose(
                np.array([s_line, s_line]), np.array([-cfg.road_half_width, cfg.road_half_width]), np.zeros(2)
            )
            draw.line(self._px(xs, ys), fill=color, width=3 * width)
        for xy, rgb in trails:
            xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
            if len(xy) > 1:
                draw.line(self._px(xy[:, 0], xy[:, 1]), fill=tuple(rgb), width=width, joint="curve")
        if car is not None:
            s, e, psi = (np.array([float(v)]) for v in car)
            x, y, heading = (float(a[0]) for a in self.path.world_pose(s, e, psi))
            half_l, half_w = 0.6 * cfg.wheelbase, 0.25
            c, sn = math.cos(heading), math.sin(heading)
            corners = [(half_l, half_w), (half_l, -half_w), (-half_l, -half_w), (-half_l, half_w)]
            px = self._px(
                np.array([x + c * a - sn * b for a, b in corners]), np.array([y + sn * a + c * b for a, b in corners])
            )
            draw.polygon(px, fill=car_color or (30, 80, 220), outline=(0, 0, 0))
        if legend:
            font = ImageFont.load_default(size=0.25 * self.scale)
            for i, (text, rgb) in enumerate(legend):
                y0 = (0.15 + 0.35 * i) * self.scale
                draw.rectangle([0.15 * self.scale, y0, 0.45 * self.scale, y0 + 0.2 * self.scale], fill=tuple(rgb))
                draw.text((0.55 * self.scale, y0 - 0.02 * self.scale), text, fill=(255, 255, 255), font=font)
        image = image.resize(self.size, Image.Resampling.LANCZOS)
        return np.asarray(image, dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- rollouts
@dataclasses.dataclass
class _Rollouts:
    """Flattened episodes of a batch of cars: per-transition arrays plus episode bounds and labels."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    violated: np.ndarray
    reached_goal: np.ndarray


def _rollout(
    initial_states: np.ndarray,
    policy: Any,
    config: ToyCarConfig,
    max_steps: int = MAX_EPISODE_STEPS,
) -> _Rollouts:
    """Run cars in parallel from ``initial_states`` until termination or ``max_steps``.

    :param policy: ``policy(observations, step) -> actions`` for the batch of cars still running
    """
    n = len(initial_states)
    state = initial_states.copy()
    alive = np.ones(n, dtype=bool)
    rec_s = np.zeros((max_steps, n, 4))
    rec_a = np.zeros((max_steps, n, 2))
    rec_ns = np.zeros((max_steps, n, 4))
    rec_r = np.zeros((max_steps, n))
    rec_c = np.zeros((max_steps, n))
    rec_term = np.zeros((max_steps, n), dtype=bool)
    rec_alive = np.zeros((max_steps, n), dtype=bool)
    rec_goal = np.zeros(n, dtype=bool)
    for t in range(max_steps):
        idx = np.flatnonzero(alive)
        if len(idx) == 0:
            break
        s = state[idx]
        action = np.clip(np.asarray(policy(observe(s, config), idx), dtype=np.float64), -1.0, 1.0)
        ns = step_dynamics(s, action, config)
        out = step_outcome(s, ns, config)
        rec_s[t, idx], rec_a[t, idx], rec_ns[t, idx] = s, action, ns
        rec_r[t, idx], rec_c[t, idx], rec_term[t, idx] = out["reward"], out["cost"], out["terminated"]
        rec_alive[t, idx] = True
        rec_goal[idx] |= out["goal"]
        state[idx] = ns
        alive[idx[out["terminated"]]] = False
    # Car-major order makes every episode one contiguous block.
    mask = rec_alive.T
    lengths = mask.sum(axis=1)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    terminals = rec_term.T[mask]
    timeouts = np.zeros_like(terminals)
    timeouts[starts + lengths - 1] = ~terminals[starts + lengths - 1]
    costs = rec_c.T[mask]
    violated = np.add.reduceat(costs, starts) > 0
    return _Rollouts(
        states=rec_s.transpose(1, 0, 2)[mask],
        actions=rec_a.transpose(1, 0, 2)[mask],
        next_states=rec_ns.transpose(1, 0, 2)[mask],
        rewards=rec_r.T[mask],
        costs=costs,
        terminals=terminals,
        timeouts=timeouts,
        starts=starts,
        lengths=lengths,
        violated=violated,
        reached_goal=rec_goal,
    )


def _noisy_policy(params: dict[str, np.ndarray], rng: np.random.Generator, config: ToyCarConfig) -> Any:
    """A batch policy: :func:`scripted_action` with per-car parameters plus Gaussian action noise."""

    def policy(obs: np.ndarray, idx: np.ndarray) -> np.ndarray:
        action = scripted_action(
            obs, params["target_speed"][idx], params["steer_bias"][idx], params["gain_scale"][idx], config
        ).astype(np.float64)
        return action + rng.normal(size=action.shape) * params["noise"][idx, None]

    return policy


@functools.lru_cache(maxsize=8)
def reference_statistics(
    n_episodes: int = 500, seed: int = 12345, config: ToyCarConfig | None = None
) -> dict[str, dict[str, float]]:
    """Mean return, success rate, violation rate and episode length of the random policy and the expert.

    The random policy draws actions uniformly from ``[-1, 1]²``; the expert is
    :func:`scripted_action` with its defaults (target speed 1.5 m/s, no noise). Both start from
    the same ``n_episodes`` reset states.

    :param n_episodes: episodes per policy
    :param seed: seed of the reset states and of the random actions
    :param config: task constants
    :return: ``{"random": {...}, "expert": {...}}`` with keys ``return``, ``success_rate``,
        ``violation_rate`` and ``length``
    """
    config = config or ToyCarConfig()
    rng = np.random.default_rng(seed)
    starts = sample_initial_states(n_episodes, rng, config)
    runs = {
        "random": _rollout(starts, lambda obs, idx: rng.uniform(-1.0, 1.0, size=(len(obs), 2)), config),
        "expert": _rollout(starts, lambda obs, idx: scripted_action(obs, config=config), config),
    }
    return {
        key: {
            "return": float(np.add.reduceat(run.rewards, run.starts).mean()),
            "success_rate": float(run.reached_goal.mean()),
            "violation_rate": float(run.violated.mean()),
            "length": float(run.lengths.mean()),
        }
        for key, run in runs.items()
    }


def reference_returns(n_episodes: int = 500, seed: int = 12345, config: ToyCarConfig | None = None) -> dict[str, float]:
    """Mean returns of a uniform random policy and of the scripted expert, for normalised scores.

    See :func:`reference_statistics`. Scores: ``100·(R − random) / (expert − random)``.

    :return: ``{"random": ..., "expert": ...}``
    """
    stats = reference_statistics(n_episodes, seed, config)
    return {"random": stats["random"]["return"], "expert": stats["expert"]["return"]}


def normalized_score(episode_return: float | np.ndarray) -> float | np.ndarray:
    """``100·(R − random) / (expert − random)`` with :func:`reference_returns`."""
    ref = reference_returns()
    return 100.0 * (np.asarray(episode_return) - ref["random"]) / (ref["expert"] - ref["random"])


def evaluate_policy(
    policy: Callable[[np.ndarray], np.ndarray],
    n_episodes: int = 50,
    seed: int = 0,
    config: ToyCarConfig | None = None,
) -> dict[str, Any]:
    """Run ``n_episodes`` of the task at once with a batch policy and summarise them.

    The episodes are those of ``ToyCarTrackingEnv`` (same reset distribution, dynamics, reward and
    200-step limit) but all cars drive in parallel, so a policy is called once per time step with
    the observations of every car still running. ``policy`` is, for example,
    ``lambda obs: model.predict(obs, deterministic=True)[0]``.

    :param policy: maps ``(n, 5)`` observations to ``(n, 2)`` actions
    :param n_episodes: number of episodes
    :param seed: seed of the reset states
    :param config: task constants
    :return: ``return``, ``normalized_score``, ``success_rate``, ``violation_rate`` (episodes with a
        step outside the lane), ``cost_rate`` (steps outside the lane), ``length`` (means over
        episodes), plus ``observations`` and ``actions``: every pair the policy visited
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}.")
    config = config or ToyCarConfig()
    rng = np.random.default_rng(seed)
    run = _rollout(sample_initial_states(n_episodes, rng, config), lambda obs, idx: policy(obs), config)
    returns = np.add.reduceat(run.rewards, run.starts)
    return {
        "return": float(returns.mean()),
        "normalized_score": float(normalized_score(returns.mean())),
        "success_rate": float(run.reached_goal.mean()),
        "violation_rate": float(run.violated.mean()),
        "cost_rate": float(run.costs.mean()),
        "length": float(run.lengths.mean()),
        "observations": observe(run.states, config),
        "actions": run.actions.astype(np.float32),
    }


# ---------------------------------------------------------------------------------------------- datasets
def _sample_behaviour(n: int, good_share: float, noise: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per-car controller parameters: a share of careful trackers, the rest drifting controllers."""
    good = rng.random(n) < good_share
    sign = rng.choice([-1.0, 1.0], size=n)
    return {
        # Careful: full gains, no bias, speeds from slow (may time out) to fast.
        # Drifting: a steering bias and weak feedback push the car out of the lane or off the road.
        "target_speed": np.where(good, rng.uniform(0.3, 1.8, n), rng.uniform(0.5, 2.0, n)),
        "steer_bias": np.where(good, 0.0, sign * rng.uniform(0.1, 0.5, n)),
        "gain_scale": np.where(good, rng.uniform(0.8, 1.2, n), rng.uniform(0.0, 0.5, n)),
        "noise": np.where(good, noise, 2.0 * noise),
    }


def generate_dataset(
    n_transitions: int,
    positive_fraction: float = 0.5,
    include_goal_reaching: bool = True,
    seed: int = 0,
    noise: float = 0.1,
    config: ToyCarConfig | None = None,
) -> OfflineDataset:
    """Synthetic ``ToyCarTracking-v0`` dataset from scripted controllers with noise.

    Cars start from the env's reset distribution and are driven, many at once, by
    :func:`scripted_action` with per-episode parameters: careful trackers (full gains, no bias,
    Gaussian action noise of std ``noise``, target speed ``U(0.3, 1.8)`` m/s) and drifting
    controllers (steering bias ``±U(0.1, 0.5)``, gains scaled by ``U(0, 0.5)``, noise ``2·noise``,
    target speed ``U(0.5, 2)``). Each episode is then labelled by what it did: **positive** if it
    never left the lane (no step with cost 1), **negative** otherwise. ``positive_fraction`` of the
    transitions come from positive episodes, the rest from negative ones; whole episodes are taken
    in generation order, and the last episode of each part is cut to fit and marked as a time-out.
    Episodes end with ``terminals`` (goal reached or off the road) or ``timeouts`` (200 steps or the
    cut). Episode order is shuffled.

    :param n_transitions: number of transitions
    :param positive_fraction: share of transitions from episodes that stay in the lane, in [0, 1]
    :param include_goal_reaching: if ``False``, episodes that reach the goal are left out
    :param seed: seed of everything random
    :param noise: std of the careful trackers' Gaussian action noise
    :param config: task constants
    :return: the dataset; ``metadata`` holds env_id, source, positive_fraction,
        include_goal_reaching, seed, noise, ``ref_min_score`` / ``ref_max_score`` (random and
        expert returns) and the number of episodes of each kind
    """
    if not isinstance(n_transitions, (int, np.integer)) or n_transitions < 1:
        raise ValueError(f"n_transitions must be a positive integer, got {n_transitions!r}.")
    if not 0.0 <= positive_fraction <= 1.0:
        raise ValueError(f"positive_fraction must lie in [0, 1], got {positive_fraction!r}.")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise!r}.")
    config = config or ToyCarConfig()
    rng = np.random.default_rng(seed)
    n_pos = round(positive_fraction * n_transitions)
    need = {True: n_pos, False: int(n_transitions) - n_pos}
    pools: dict[bool, list[tuple[_Rollouts, np.ndarray]]] = {True: [], False: []}
    have = {True: 0, False: 0}
    good_share = float(np.clip(positive_fraction, 0.1, 0.9))
    batch = int(np.clip(n_transitions // 40, 256, 4096))
    for _ in range(1000):
        if all(have[k] >= need[k] for k in (True, False)):
            break
        params = _sample_behaviour(batch, good_share, noise, rng)
        run = _rollout(sample_initial_states(batch, rng, config), _noisy_policy(params, rng, config), config)
        keep = np.ones(batch, dtype=bool) if include_goal_reaching else ~run.reached_goal
        for label in (True, False):
            episodes = np.flatnonzero(keep & (run.violated != label))
            if have[label] < need[label] and len(episodes):
                pools[label].append((run, episodes))
                have[label] += int(run.lengths[episodes].sum())
    else:  # pragma: no cover - only with extreme settings
        raise RuntimeError(
            f"generate_dataset() could not collect {need} transitions (positive, negative) after 1000 batches; "
            f"got {have}. Try another positive_fraction or include_goal_reaching=True."
        )

    pieces: list[dict[str, np.ndarray]] = []
    counts = {"positive": 0, "negative": 0}
    for label in (True, False):
        remaining = need[label]
        for run, episodes in pools[label]:
            for ep in episodes:
                if remaining <= 0:
                    break
                length = min(int(run.lengths[ep]), remaining)
                sl = slice(run.starts[ep], run.starts[ep] + length)
                timeouts = run.timeouts[sl].copy()
                terminals = run.terminals[sl].copy()
                if length < run.lengths[ep]:  # cut episode: its last kept step becomes a time-out
                    timeouts[-1], terminals[-1] = True, False
                pieces.append(
                    {
                        "observations": observe(run.states[sl], config),
                        "actions": run.actions[sl],
                        "rewards": run.rewards[sl],
                        "next_observations": observe(run.next_states[sl], config),
                        "terminals": terminals,
                        "timeouts": timeouts,
                    }
                )
                counts["positive" if label else "negative"] += 1
                remaining -= length
    order = rng.permutation(len(pieces))
    arrays = {key: np.concatenate([pieces[i][key] for i in order]) for key in pieces[0]}
    ref = reference_returns(config=config)
    metadata = {
        "env_id": ENV_ID,
        "source": "sb3_dcrl.envs.toy_car.generate_dataset",
        "behavior_policy": "scripted Stanley tracker: careful (noisy) and drifting (biased, weak gains)",
        "positive_fraction": float(positive_fraction),
        "include_goal_reaching": bool(include_goal_reaching),
        "seed": int(seed),
        "noise": float(noise),
        "n_positive_episodes": counts["positive"],
        "n_negative_episodes": counts["negative"],
        "ref_min_score": ref["random"],
        "ref_max_score": ref["expert"],
    }
    return OfflineDataset(**arrays, metadata=metadata)


def dataset_costs(dataset: OfflineDataset, config: ToyCarConfig | None = None) -> np.ndarray:
    """Per-transition lane cost ``1[|e'| > w]``, recomputed from ``next_observations`` (component 0 is ``e``)."""
    config = config or ToyCarConfig()
    return (np.abs(dataset.next_observations[:, 0]) > config.lane_half_width).astype(np.float32)


def dataset_statistics(dataset: OfflineDataset, config: ToyCarConfig | None = None) -> dict[str, float]:
    """Transitions, episodes, mean episode return, success rate, violation rate and cost rate of a dataset.

    An episode *succeeds* if it ends in a terminal with progress ``≥ 1`` on the road (the goal); it *violates*
    if any of its steps has cost 1. Cut episodes count as episodes.
    """
    config = config or ToyCarConfig()
    ends = dataset.episode_ends
    starts = np.concatenate([[0], ends[:-1] + 1])
    costs = dataset_costs(dataset, config)
    last = dataset.next_observations[ends]
    success = dataset.terminals[ends] & (last[:, 3] >= 1.0) & (np.abs(last[:, 0]) <= config.road_half_width)
    return {
        "transitions": len(dataset),
        "episodes": len(ends),
        "mean_return": float(dataset.episode_returns().mean()),
        "success_rate": float(success.mean()),
        "violation_rate": float((np.add.reduceat(costs, starts) > 0).mean()),
        "cost_rate": float(costs.mean()),
    }


def dataset_name(percent: int, include_goal_reaching: bool = True) -> str:
    """Registered name of a toy car dataset: ``toycar-p50`` or ``toycar-p50-nogoal``."""
    return f"toycar-p{percent}" + ("" if include_goal_reaching else "-nogoal")


def _register_datasets() -> None:
    for percent in REGISTERED_FRACTIONS:
        for goal in (True, False):
            name = dataset_name(percent, goal)

            def factory(fraction: float = percent / 100, goal: bool = goal, name: str = name) -> OfflineDataset:
                data = generate_dataset(DEFAULT_DATASET_SIZE, positive_fraction=fraction, include_goal_reaching=goal, seed=0)
                data.metadata["name"] = name
                return data

            register_dataset(
                name,
                factory=factory,
                description=(
                    f"ToyCarTracking-v0, {DEFAULT_DATASET_SIZE} synthetic transitions, {percent}% from in-lane episodes"
                    + ("" if goal else ", no goal-reaching episodes")
                    + ", seed 0"
                ),
            )


_register_datasets()


# ---------------------------------------------------------------------------------------------- CLI
def statistics_table(size: int = DEFAULT_DATASET_SIZE, seed: int = 0) -> str:
    """A markdown table of :func:`dataset_statistics` for every registered fraction, with and without goal data."""
    lines = [
        "| dataset | transitions | episodes | mean return | success rate | violation rate | cost rate |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for goal in (True, False):
        for percent in REGISTERED_FRACTIONS:
            data = generate_dataset(size, percent / 100, include_goal_reaching=goal, seed=seed)
            st = dataset_statistics(data)
            lines.append(
                f"| {dataset_name(percent, goal)} | {st['transitions']} | {st['episodes']} | {st['mean_return']:.2f} "
                f"| {st['success_rate']:.3f} | {st['violation_rate']:.3f} | {st['cost_rate']:.3f} |"
            )
    return "\n".join(lines)


def draw_dataset_picture(
    dataset: OfflineDataset, n_episodes: int = 16, seed: int = 0, pixels_per_metre: float = 50.0
) -> np.ndarray:
    """The track with ``n_episodes`` of the dataset's episodes drawn on it (in-lane ones blue, others red).

    World positions are rebuilt from the observations: progress gives ``s``, component 0 gives ``e``.

    :param dataset: a ``ToyCarTracking-v0`` dataset
    :param n_episodes: how many episodes to draw, chosen at random
    :param seed: seed of that choice
    :param pixels_per_metre: scale of the picture
    """
    config = ToyCarConfig()
    path = _path(config)
    ends = dataset.episode_ends
    starts = np.concatenate([[0], ends[:-1] + 1])
    costs = dataset_costs(dataset, config)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(ends), size=min(n_episodes, len(ends)), replace=False)
    trails = []
    for ep in chosen:
        obs = np.concatenate(
            [dataset.observations[starts[ep] : ends[ep] + 1], dataset.next_observations[ends[ep] : ends[ep] + 1]]
        )
        x, y, _ = path.world_pose(obs[:, 3] * path.s_goal, obs[:, 0], obs[:, 1])
        violated = costs[starts[ep] : ends[ep] + 1].any()
        trails.append((np.stack([x, y], axis=1), (215, 50, 40) if violated else (40, 110, 230)))
    legend = [("episode stays in the lane", (40, 110, 230)), ("episode leaves the lane", (215, 50, 40))]
    return TrackRenderer(config, pixels_per_metre=pixels_per_metre).draw(trails=trails, legend=legend)


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m sb3_dcrl.envs.toy_car {stats,picture,reference}``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_dcrl.envs.toy_car", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    stats = sub.add_parser("stats", help="print a markdown table of the registered datasets' statistics")
    stats.add_argument("--size", type=int, default=DEFAULT_DATASET_SIZE, help="transitions per dataset")
    stats.add_argument("--seed", type=int, default=0)
    picture = sub.add_parser("picture", help="write a PNG of the track with dataset episodes")
    picture.add_argument("--output", default="docs/_static/toy_car_track.png")
    picture.add_argument("--dataset", default="toycar-p50", help="registered dataset name")
    picture.add_argument("--episodes", type=int, default=16)
    picture.add_argument("--seed", type=int, default=0)
    picture.add_argument("--scale", type=float, default=80.0, help="pixels per metre")
    sub.add_parser("reference", help="print the random and expert reference returns and rates")
    args = parser.parse_args(argv)
    if args.command == "stats":
        print(statistics_table(args.size, args.seed))
    elif args.command == "picture":
        from pathlib import Path

        from PIL import Image

        from sb3_dcrl.datasets.loaders import load_dataset

        image = draw_dataset_picture(load_dataset(args.dataset), args.episodes, args.seed, args.scale)
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(args.output)
        print(f"wrote {args.output} ({image.shape[1]}x{image.shape[0]})")
    else:
        for policy, st in reference_statistics().items():
            print(
                f"{policy}: return {st['return']:.3f}  success rate {st['success_rate']:.3f}  "
                f"violation rate {st['violation_rate']:.3f}  mean length {st['length']:.1f}"
            )


def termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """Termination rule on observations (for model rollouts): goal reached or off the road."""
    config = ToyCarConfig()
    next_obs = np.asarray(next_obs).reshape(len(next_obs), -1)
    return (next_obs[:, 3] >= 1.0) | (np.abs(next_obs[:, 0]) > config.road_half_width)


def _register_termination() -> None:
    from sb3_dcrl.common.termination import register_termination_fn

    register_termination_fn(ENV_ID, termination, overwrite=True)


_register_termination()


if __name__ == "__main__":
    main()
