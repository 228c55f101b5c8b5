"""Bounded FIFO buffer of model-rollout transitions for DCRL-DFI (DESIGN.md §3).

Unlike SB3's ``ReplayBuffer`` (numpy storage, one environment step per ``add``), model rollouts
arrive in large batches already on the training device, so the storage is preallocated torch
tensors on that device and ``add`` writes a whole batch. ``sample`` returns SB3's
``ReplayBufferSamples``, so a training step can mix real and model samples without caring
where they came from.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import get_device


class ModelRolloutBuffer:
    """FIFO of model transitions ``(s, a, r, s', done)``; the oldest are overwritten when full.

    :param buffer_size: capacity in transitions
    :param observation_space: observation space (a flat ``Box``)
    :param action_space: action space (a flat ``Box``)
    :param device: torch device of the storage and of the samples
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
    ) -> None:
        if not isinstance(buffer_size, (int, np.integer)) or buffer_size < 1:
            raise ValueError(f"buffer_size must be a positive integer, got {buffer_size!r}.")
        if not isinstance(observation_space, spaces.Box):
            raise TypeError(f"observation_space must be a gymnasium Box, got {observation_space}.")
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"action_space must be a gymnasium Box, got {action_space}.")
        self.buffer_size = int(buffer_size)
        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_dim = int(np.prod(observation_space.shape))
        self.action_dim = int(np.prod(action_space.shape))
        self.device = get_device(device)

        def zeros(dim: int) -> th.Tensor:
            return th.zeros(self.buffer_size, dim, dtype=th.float32, device=self.device)

        self.observations = zeros(self.obs_dim)
        self.actions = zeros(self.action_dim)
        self.rewards = zeros(1)
        self.next_observations = zeros(self.obs_dim)
        self.dones = zeros(1)
        self.pos = 0
        self.full = False

    @property
    def capacity(self) -> int:
        """Maximum number of stored transitions."""
        return self.buffer_size

    def size(self) -> int:
        """Number of stored transitions."""
        return self.buffer_size if self.full else self.pos

    def reset(self) -> None:
        """Forget all transitions (the storage stays allocated)."""
        self.pos = 0
        self.full = False

    def add(
        self,
        obs: np.ndarray | th.Tensor,
        actions: np.ndarray | th.Tensor,
        rewards: np.ndarray | th.Tensor,
        next_obs: np.ndarray | th.Tensor,
        dones: np.ndarray | th.Tensor,
    ) -> None:
        """Append a batch of ``N`` transitions (numpy or torch).

        :param obs: ``(N, obs_dim)``
        :param actions: ``(N, action_dim)``
        :param rewards: ``(N,)`` or ``(N, 1)``
        :param next_obs: ``(N, obs_dim)``
        :param dones: ``(N,)`` or ``(N, 1)``, true terminations (bool or float)
        """
        fields = {
            "obs": self._as_rows(obs, "obs", self.obs_dim),
            "actions": self._as_rows(actions, "actions", self.action_dim),
            "rewards": self._as_rows(rewards, "rewards", 1),
            "next_obs": self._as_rows(next_obs, "next_obs", self.obs_dim),
            "dones": self._as_rows(dones, "dones", 1),
        }
        n = len(fields["obs"])
        for name, value in fields.items():
            if len(value) != n:
                raise ValueError(f"'{name}' has {len(value)} rows but 'obs' has {n}.")
        if n == 0:
            return
        if n > self.buffer_size:
            # Only the newest buffer_size transitions would survive anyway.
            fields = {name: value[-self.buffer_size :] for name, value in fields.items()}
            n = self.buffer_size
        storage = (self.observations, self.actions, self.rewards, self.next_observations, self.dones)
        first = min(n, self.buffer_size - self.pos)  # rows before the wrap-around
        for target, value in zip(storage, fields.values(), strict=True):
            target[self.pos : self.pos + first] = value[:first]
            target[: n - first] = value[first:]
        if self.pos + n >= self.buffer_size:
            self.full = True
        self.pos = (self.pos + n) % self.buffer_size

    def sample(self, batch_size: int) -> ReplayBufferSamples:
        """Sample ``batch_size`` transitions uniformly with replacement (as SB3's ``ReplayBuffer``).

        :return: ``ReplayBufferSamples`` with ``observations (B, obs_dim)``, ``actions (B, action_dim)``,
            ``next_observations (B, obs_dim)``, ``dones (B, 1)`` and ``rewards (B, 1)``, float32 on ``device``
        """
        if self.size() == 0:
            raise RuntimeError("Cannot sample from an empty ModelRolloutBuffer: add model rollouts first.")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
        idx = th.randint(self.size(), (batch_size,), device=self.device)
        return ReplayBufferSamples(
            observations=self.observations[idx],
            actions=self.actions[idx],
            next_observations=self.next_observations[idx],
            dones=self.dones[idx],
            rewards=self.rewards[idx],
        )

    def _as_rows(self, value: np.ndarray | th.Tensor, name: str, dim: int) -> th.Tensor:
        tensor = th.as_tensor(value, device=self.device).to(th.float32)
        if dim == 1 and tensor.ndim == 1:
            tensor = tensor.unsqueeze(1)
        if tensor.ndim != 2 or tensor.shape[1] != dim:
            expected = "(N,) or (N, 1)" if dim == 1 else f"(N, {dim})"
            raise ValueError(f"'{name}' must have shape {expected}, got {tuple(tensor.shape)}.")
        return tensor

    def __repr__(self) -> str:
        return (
            f"ModelRolloutBuffer(size={self.size()}, capacity={self.capacity}, obs_dim={self.obs_dim}, "
            f"action_dim={self.action_dim}, device={self.device})"
        )
