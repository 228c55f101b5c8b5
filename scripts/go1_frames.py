"""Frames of the expert trot on four Go1 envs, saved as one PNG (docs/_static/go1_variants.png).

Run: MUJOCO_GL=egl python scripts/go1_frames.py   (or MUJOCO_GL=osmesa)
"""

import matplotlib

matplotlib.use("Agg")
import gymnasium as gym
import matplotlib.pyplot as plt

import sb3_dcrl  # noqa: F401
from sb3_dcrl.envs.go1 import TrotController

ENV_IDS = ("Go1-v0", "Go1Rough-v0", "Go1Slope-v0", "Go1Payload-v0")
fig, axes = plt.subplots(2, 2, figsize=(9.6, 7.2))
for env_id, ax in zip(ENV_IDS, axes.flat, strict=True):
    env = gym.make(env_id, render_mode="rgb_array", width=480, height=360)
    obs, _info = env.reset(seed=0, options={"command": (0.5, 0.0, 0.0)})
    controller = TrotController()
    for _step in range(120):  # 2.4 s of trotting
        obs, *_ = env.step(controller.predict(obs, deterministic=True)[0])
    ax.imshow(env.render())
    ax.set_title(env_id)
    ax.axis("off")
    env.close()
fig.tight_layout()
fig.savefig("docs/_static/go1_variants.png", dpi=80)
print("wrote docs/_static/go1_variants.png")
