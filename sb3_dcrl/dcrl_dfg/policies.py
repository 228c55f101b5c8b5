"""Policies of DCRL_DFG: SB3's TD3 policy with the fused Q + DFF critic ensemble (two DFF networks)."""

from sb3_dcrl.common.policies import DCRLPolicy

#: The default policy: MLP actor, and an ensemble critic of 2 Q-networks and 2 DFF networks.
MlpPolicy = DCRLPolicy

__all__ = ["MlpPolicy"]
