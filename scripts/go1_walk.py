"""The walking bound of the tests, and why the servos are stiffer than kp = 35.

The noiseless trot on Go1-v0, seed 0, a fixed 0.5 m/s forward command, 10 s (500 steps), with the
env's servo gains (kp = 60, kd = 1.5) and with MuJoCo Playground's Go1 gains (kp = 35, kd = 0.5).

Run: python scripts/go1_walk.py
"""

import gymnasium as gym
import numpy as np

import sb3_dcrl  # noqa: F401
from sb3_dcrl.envs.go1 import TrotController

for kp, kd in ((60.0, 1.5), (35.0, 0.5)):
    env = gym.make("Go1-v0", kp=kp, kd=kd)
    controller = TrotController(kp=kp)
    obs, _info = env.reset(seed=0, options={"command": (0.5, 0.0, 0.0)})
    heights, errors, fell = [], [], False
    for _step in range(500):
        obs, _, fell, _, info = env.step(controller.predict(obs, deterministic=True)[0])
        heights.append(info["base_height"])
        errors.append(info["lin_vel_error"])
        if fell:
            break
    print(
        f"kp={kp:g} kd={kd:g}: forward distance {info['forward_distance']:.2f} m in {len(heights) * 0.02:.1f} s, "
        f"mean trunk height {np.mean(heights):.3f} m, mean velocity error {np.mean(errors):.3f} m/s, fell: {fell}"
    )
