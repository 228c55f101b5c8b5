from sb3_dcrl.dcrl_dfi.dcrl_dfi import DCRL_DFI
from sb3_dcrl.dcrl_dfi.policies import MlpPolicy

__all__ = ["DCRL_DFI", "MlpPolicy"]
