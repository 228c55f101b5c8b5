"""The package's own environments, registered with gymnasium on ``import sb3_dcrl``."""

from __future__ import annotations

from gymnasium.envs.registration import register, registry


def register_envs() -> None:
    """Register the package's environments (idempotent)."""
    if "ToyCarTracking-v0" not in registry:
        register(
            id="ToyCarTracking-v0",
            entry_point="sb3_dcrl.envs.toy_car:ToyCarTrackingEnv",
            max_episode_steps=200,
        )
