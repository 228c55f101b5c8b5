"""Env steps per second of the Go1 envs while the noiseless trot walks (controller time excluded).

Run: python scripts/go1_speed.py
"""

import os
import time
import timeit

import gymnasium as gym

import sb3_dcrl  # noqa: F401
from sb3_dcrl.envs.go1 import GO1_ENV_IDS, TrotController

controller = TrotController()
for env_id in GO1_ENV_IDS:
    env = gym.make(env_id)
    obs, _info = env.reset(seed=0)
    step_time = 0.0
    for _step in range(2000):
        action, _state = controller.predict(obs, deterministic=True)
        start = time.perf_counter()
        obs, _reward, terminated, truncated, _info = env.step(action)
        step_time += time.perf_counter() - start
        if terminated or truncated:
            obs, _info = env.reset()
    print(f"{env_id}: {2000 / step_time:.0f} env steps/s")

obs, _ = gym.make("Go1-v0").reset(seed=0)
runs = timeit.repeat(lambda: controller.predict(obs), number=500, repeat=3)
print(f"TrotController: {1e3 * min(runs) / 500:.2f} ms per action")
print(f"load average while measuring: {os.getloadavg()[0]:.1f}")
