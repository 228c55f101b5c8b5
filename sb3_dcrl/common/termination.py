"""Task termination functions for the model rollouts of DCRL-DFI (``docs/design.md``).

A learned dynamics model predicts the next state and the reward but not whether the episode
ends; like MBPO and MOPO, the termination is computed from the predicted next state with the
task's own rule. A termination function is vectorised over a batch::

    fn(obs, actions, next_obs) -> np.ndarray  # shape (N,), dtype bool, True = true termination

The built-in rules reproduce ``is_healthy`` of the Gymnasium ``-v5`` MuJoCo tasks with their
default arguments (``exclude_current_positions_from_observation=True``, so the x position, and
for Ant the y position too, are not in the observation and ``obs[0]`` is the torso height).
Time-limit truncations are not terminations and are never reported here.

The package's own environments add theirs with :func:`register_termination_fn` when
:mod:`sb3_dcrl.envs` is imported (``import sb3_dcrl`` does it); this module imports nothing above
:mod:`sb3_dcrl.common`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np

#: ``fn(obs, actions, next_obs) -> bool array of shape (N,)``
TerminationFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

_TERMINATION_FNS: dict[str, TerminationFn] = {}


def never_terminate(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """The generic rule: no transition terminates (HalfCheetah, tasks without a known rule)."""
    return np.zeros(len(next_obs), dtype=bool)


def hopper_v5_termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """``Hopper-v5`` (default arguments): terminate when the hopper is unhealthy.

    Healthy means, with strict inequalities as in ``HopperEnv.is_healthy``: every element of
    ``obs[1:]`` in ``(-100, 100)`` (``healthy_state_range``), the height ``obs[0]`` in
    ``(0.7, inf)`` (``healthy_z_range``) and the torso angle ``obs[1]`` in ``(-0.2, 0.2)``
    (``healthy_angle_range``). The environment checks the state range on the unclipped
    velocities; the observation clips them to ``[-10, 10]``, so on observations the state-range
    check only catches non-finite values and out-of-range joint angles.
    """
    next_obs = _check_batch(next_obs, "next_obs", dims=(11,))
    z, angle = next_obs[:, 0], next_obs[:, 1]
    healthy_state = np.all((next_obs[:, 1:] > -100.0) & (next_obs[:, 1:] < 100.0), axis=1)
    healthy = healthy_state & (z > 0.7) & (angle > -0.2) & (angle < 0.2)
    return ~healthy


def walker2d_v5_termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """``Walker2d-v5`` (default arguments): terminate when the walker is unhealthy.

    Healthy means the height ``obs[0]`` in ``(0.8, 2.0)`` and the torso angle ``obs[1]`` in
    ``(-1, 1)`` (strict, as in ``Walker2dEnv.is_healthy``). Non-finite states are unhealthy.
    """
    next_obs = _check_batch(next_obs, "next_obs", dims=(17,))
    z, angle = next_obs[:, 0], next_obs[:, 1]
    healthy = (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)
    return ~(healthy & np.all(np.isfinite(next_obs), axis=1))


def ant_v5_termination(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """``Ant-v5`` (default arguments): terminate when the ant is unhealthy.

    Healthy means, as in ``AntEnv.is_healthy``, a finite state vector and the torso height
    ``obs[0]`` in the closed interval ``[0.2, 1.0]`` (``healthy_z_range``). The state vector
    ``(qpos, qvel)`` appears in the observation as its first 27 entries (x and y excluded);
    the contact forces that follow (105-D default observation) are not part of the rule.
    """
    next_obs = _check_batch(next_obs, "next_obs", dims=(27, 105))
    z = next_obs[:, 0]
    healthy = np.all(np.isfinite(next_obs[:, :27]), axis=1) & (z >= 0.2) & (z <= 1.0)
    return ~healthy


def register_termination_fn(env_id: str, fn: TerminationFn, overwrite: bool = False) -> None:
    """Register the termination rule of an environment for :func:`termination_fn`.

    :param env_id: Gymnasium id, e.g. ``"ToyCarTracking-v0"``
    :param fn: vectorised ``fn(obs, actions, next_obs) -> bool array of shape (N,)``
    :param overwrite: replace an existing rule instead of raising
    """
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a non-empty string, got {env_id!r}.")
    if not callable(fn):
        raise TypeError(f"The termination function for '{env_id}' must be callable, got {type(fn).__name__}.")
    if env_id in _TERMINATION_FNS and not overwrite and _TERMINATION_FNS[env_id] is not fn:
        raise ValueError(f"A termination function is already registered for '{env_id}'; pass overwrite=True to replace it.")
    _TERMINATION_FNS[env_id] = fn


def registered_termination_fns() -> list[str]:
    """The environment ids that have a registered termination rule, sorted."""
    return sorted(_TERMINATION_FNS)


def termination_fn(env_id: str | None) -> TerminationFn:
    """The termination rule of an environment.

    :param env_id: Gymnasium id. ``None`` gives :func:`never_terminate` silently; an id with no
        registered rule gives :func:`never_terminate` with a warning, since a missing rule lets
        model rollouts run through states where the real episode would have ended.
    :return: vectorised ``fn(obs, actions, next_obs) -> bool array of shape (N,)``
    """
    if env_id is None:
        return never_terminate
    if env_id not in _TERMINATION_FNS:
        warnings.warn(
            f"No termination function is registered for '{env_id}': model rollouts will never terminate. "
            f"Known: {registered_termination_fns()}. Use register_termination_fn() to add one.",
            stacklevel=2,
        )
        return never_terminate
    return _TERMINATION_FNS[env_id]


def _check_batch(array: np.ndarray, name: str, dims: tuple[int, ...]) -> np.ndarray:
    # The rules index observation entries, so a different layout (e.g. x position included)
    # would silently test the wrong quantity: refuse it.
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[1] not in dims:
        expected = " or ".join(f"(N, {d})" for d in dims)
        raise ValueError(f"'{name}' must have shape {expected} (default -v5 observation), got {array.shape}.")
    return array


register_termination_fn("Hopper-v5", hopper_v5_termination)
register_termination_fn("Walker2d-v5", walker2d_v5_termination)
register_termination_fn("HalfCheetah-v5", never_terminate)
register_termination_fn("Ant-v5", ant_v5_termination)
