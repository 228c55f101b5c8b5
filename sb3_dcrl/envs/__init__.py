"""The package's own environments, registered with gymnasium on ``import sb3_dcrl``.

Importing this package also registers, with :mod:`sb3_dcrl.datasets` and
:mod:`sb3_dcrl.common.termination`, the environments' dataset names (``toycar-*``,
``go1-*``), Go1's scripted dataset maker and the toy car's termination rule: registration flows
from the environments down to those layers, which never import the environments.
"""

from __future__ import annotations

from typing import Any

from gymnasium.envs.registration import register, registry

from sb3_dcrl.envs import go1, toy_car

#: Go1 env ids and their keyword arguments: the training env (flat ground) and the
#: generalisation variants, which no dataset contains (see docs/go1.md).
GO1_ENVS: dict[str, dict[str, Any]] = {
    "Go1-v0": {},
    "Go1Rough-v0": {"terrain": "rough", "rough_height": 0.08},
    "Go1Slope-v0": {"terrain": "slope", "slope_deg": 8.0},
    "Go1LowFriction-v0": {"foot_friction": 0.25},
    "Go1Payload-v0": {"payload_mass": 5.0},
}

__all__ = ["GO1_ENVS", "go1", "register_envs", "toy_car"]


def register_envs() -> None:
    """Register the package's environments with gymnasium (idempotent)."""
    if toy_car.ENV_ID not in registry:
        register(
            id=toy_car.ENV_ID,
            entry_point="sb3_dcrl.envs.toy_car:ToyCarTrackingEnv",
            max_episode_steps=toy_car.MAX_EPISODE_STEPS,
        )
    for env_id, kwargs in GO1_ENVS.items():
        if env_id not in registry:
            # 1000 steps of 0.02 s: 20 s episodes.
            register(id=env_id, entry_point="sb3_dcrl.envs.go1.env:Go1Env", max_episode_steps=1000, kwargs=kwargs)


register_envs()
