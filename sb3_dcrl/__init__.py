"""sb3_dcrl: offline reinforcement learning with dataset constraints for Stable-Baselines3."""

import os

from sb3_dcrl.dcrl_dfg import DCRL_DFG
from sb3_dcrl.dcrl_dfi import DCRL_DFI
from sb3_dcrl.envs import register_envs

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as _file:
    __version__ = _file.read().strip()

register_envs()

__all__ = ["DCRL_DFG", "DCRL_DFI", "__version__"]
