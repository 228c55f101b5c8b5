"""The scripted tracker of the toy car: the expert of the reference returns and the behaviour of its datasets."""

from __future__ import annotations

import numpy as np

from sb3_dcrl.envs.toy_car.dynamics import OBSERVATION_NAMES, ToyCarConfig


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
