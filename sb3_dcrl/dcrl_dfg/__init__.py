from sb3_dcrl.dcrl_dfg.dcrl_dfg import DCRL_DFG
from sb3_dcrl.dcrl_dfg.policies import MlpPolicy

__all__ = ["DCRL_DFG", "MlpPolicy"]
