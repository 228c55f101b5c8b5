"""Returns of the trot at half speed for several action-noise levels (how the medium noise was chosen).

8 episodes per level on Go1-v0 (seeds 0-7, random commands).

Run: python scripts/go1_noise_sweep.py
"""

import sb3_dcrl  # noqa: F401
from sb3_dcrl.envs.go1 import TrotController, evaluate_locomotion

for noise_std in (0.1, 0.15, 0.2, 0.3):
    policy = TrotController(noise_std=noise_std, speed_gain=0.5, seed=0)
    metrics = evaluate_locomotion(policy, "Go1-v0", n_episodes=8, seed=0, deterministic=False)
    print(f"noise std {noise_std}: return {metrics['episode_return']:.0f}, fall rate {metrics['fall_rate']:.3f}")
