"""The scripted trot and the two dataset behaviours on Go1-v0 and its variants (5 episodes each).

Run: python scripts/go1_eval_controller.py
"""

import sb3_dcrl  # noqa: F401
from sb3_dcrl.envs.go1 import GO1_ENV_IDS, TrotController, evaluate_locomotion, metrics_table
from sb3_dcrl.envs.go1.datasets import BEHAVIOR_KINDS

policies = {"trot (no noise)": (TrotController(), True)}
for kind in ("expert", "medium"):
    settings = BEHAVIOR_KINDS[kind]
    assert settings is not None
    policies[f"{kind} behaviour"] = (TrotController(seed=0, **settings), False)
for name, (policy, deterministic) in policies.items():
    rows = {
        env_id: evaluate_locomotion(policy, env_id, n_episodes=5, seed=100, deterministic=deterministic)
        for env_id in GO1_ENV_IDS
    }
    print(f"\n{name}\n" + metrics_table(rows))
