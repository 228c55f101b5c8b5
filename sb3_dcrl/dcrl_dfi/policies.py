"""Policies of DCRL_DFI: the DCRL policy whose critic ensemble holds 2 Q-networks and 4 DFF networks.

DFF columns: ``F(1)_1, F(1)_2`` (tolerance epsilon1), then ``F(2)_1, F(2)_2`` (epsilon2).
``DCRL_DFI`` passes ``n_feasibility=4``.
"""

from sb3_dcrl.common.policies import DCRLPolicy

MlpPolicy = DCRLPolicy

__all__ = ["MlpPolicy"]
