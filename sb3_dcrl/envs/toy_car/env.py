"""``ToyCarTrackingEnv`` (``ToyCarTracking-v0``) and :class:`ToyCarBatch`, many cars driven side by side.

The task (dynamics, observation, reward, constraint, termination) is described in
:mod:`sb3_dcrl.envs.toy_car.dynamics` and ``docs/toy_car.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_dcrl.datasets.collect import BatchStep, Rollout, rollout
from sb3_dcrl.envs.toy_car.dynamics import (
    MAX_EPISODE_STEPS,
    ToyCarConfig,
    observation_bounds,
    observe,
    reference_path,
    sample_initial_states,
    step_dynamics,
    step_outcome,
)
from sb3_dcrl.envs.toy_car.rendering import TrackRenderer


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
        self.path = reference_path(self.config)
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


class ToyCarBatch:
    """Cars driven side by side by the task's vectorised dynamics: an
    :class:`~sb3_dcrl.datasets.collect.EnvBatch` for :func:`~sb3_dcrl.datasets.collect.rollout`.

    Car ``i`` starts at ``initial_states[i]``; ``reset`` puts it back there (the seeds are
    ignored: the caller draws the initial states). A step gives the same transition as
    :class:`ToyCarTrackingEnv`, with ``infos`` holding ``cost`` and ``goal`` per car; a car is
    truncated after ``max_steps`` steps.

    :param initial_states: ``(n, 4)`` path-frame states ``(s, e, ψ, v)``
    :param config: task constants
    :param max_steps: the time limit
    """

    def __init__(
        self, initial_states: np.ndarray, config: ToyCarConfig | None = None, max_steps: int = MAX_EPISODE_STEPS
    ) -> None:
        self.config = config or ToyCarConfig()
        self.initial_states = np.array(initial_states, dtype=np.float64)
        self.num_envs = len(self.initial_states)
        self.max_steps = max_steps
        self._state = self.initial_states.copy()
        self._steps = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self, index: np.ndarray, seeds: Sequence[int | None]) -> np.ndarray:
        self._state[index] = self.initial_states[index]
        self._steps[index] = 0
        return observe(self._state[index], self.config)

    def step(self, index: np.ndarray, actions: np.ndarray) -> BatchStep:
        state = self._state[index]
        next_state = step_dynamics(state, actions, self.config)
        outcome = step_outcome(state, next_state, self.config)
        self._state[index] = next_state
        self._steps[index] += 1
        truncated = (self._steps[index] >= self.max_steps) & ~outcome["terminated"]
        infos = {"cost": outcome["cost"], "goal": outcome["goal"]}
        return observe(next_state, self.config), outcome["reward"], outcome["terminated"], truncated, infos

    def close(self) -> None:
        pass


def batch_rollout(
    initial_states: np.ndarray,
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray],
    config: ToyCarConfig,
    max_steps: int = MAX_EPISODE_STEPS,
) -> Rollout:
    """One episode per initial state, all cars at once; episodes stored in the order of the cars.

    :param initial_states: ``(n, 4)`` path-frame states
    :param policy: ``policy(observations, cars) -> actions`` for the cars still running
        (actions are clipped to ``[-1, 1]``)
    :param config: task constants
    :param max_steps: the time limit
    :return: the episodes, with the per-step ``cost`` and ``goal`` in ``infos``
    """

    def act(obs: np.ndarray, cars: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(policy(obs, cars), dtype=np.float64), -1.0, 1.0)

    batch = ToyCarBatch(initial_states, config, max_steps)
    return rollout(batch, act, n_episodes=batch.num_envs, info_keys=("cost", "goal"), order="episode")
