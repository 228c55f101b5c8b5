"""Shared fixtures: small datasets made on the fly (no downloads)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_dcrl.datasets import OfflineDataset

th.set_num_threads(1)


def pendulum_dataset(n_episodes: int = 10, noise: float = 0.5, seed: int = 0, max_steps: int = 200) -> OfflineDataset:
    """Transitions of a noisy PD controller on Pendulum-v1 (time-outs, no terminations)."""
    env = gym.make("Pendulum-v1", max_episode_steps=max_steps)
    rng = np.random.default_rng(seed)
    columns: dict[str, list] = {k: [] for k in ("o", "a", "r", "o2", "te", "tr")}
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed * 1000 + episode)
        while True:
            angle, velocity = np.arctan2(obs[1], obs[0]), obs[2]
            action = np.clip(-2.0 * angle - 0.5 * velocity + rng.normal(0.0, noise), -2.0, 2.0).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action.reshape(1))
            for key, value in zip(columns, (obs, action.reshape(1), reward, next_obs, terminated, truncated)):
                columns[key].append(value)
            obs = next_obs
            if terminated or truncated:
                break
    return OfflineDataset(
        np.array(columns["o"]),
        np.array(columns["a"]),
        np.array(columns["r"]),
        np.array(columns["o2"]),
        np.array(columns["te"]),
        np.array(columns["tr"]),
        metadata={"env_id": "Pendulum-v1", "source": "noisy PD controller (tests)"},
    )


@pytest.fixture(scope="session")
def pendulum_data() -> OfflineDataset:
    return pendulum_dataset(n_episodes=5, max_steps=100)


@pytest.fixture()
def pendulum_env() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=100)
