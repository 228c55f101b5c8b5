"""Wrappers for deploying a trained policy: the dataset-constraint shield (:mod:`sb3_dcrl.wrappers.shield`)."""

from sb3_dcrl.wrappers.shield import (
    EpisodeShieldStats,
    Shield,
    ShieldDecision,
    ShieldedPolicy,
    ShieldWrapper,
    aggregate,
)

__all__ = ["EpisodeShieldStats", "Shield", "ShieldDecision", "ShieldWrapper", "ShieldedPolicy", "aggregate"]
