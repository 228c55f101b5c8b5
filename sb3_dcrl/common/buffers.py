"""Replay buffers for offline training: the dataset itself, with its constraint (DESIGN.md §2)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dcrl.common.constraint import DatasetConstraint
from sb3_dcrl.datasets.offline import OfflineDataset


class DatasetConstraintSamples(NamedTuple):
    """A batch of real transitions, with what the dataset constraint needs.

    The first five fields are those of SB3's ``ReplayBufferSamples`` (``dones`` is 1 only for a true
    termination; a time-out bootstraps). ``indices`` are the dataset indices of the states and
    ``next_indices`` the dataset index of each next state, or -1 where it is not a dataset state
    (the last transition of an episode).
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    indices: th.Tensor
    next_indices: th.Tensor
    discounts: th.Tensor | None = None


class DatasetConstraintReplayBuffer(ReplayBuffer):
    """An SB3 ``ReplayBuffer`` whose content is a fixed :class:`OfflineDataset`.

    No storage is allocated: the buffer's arrays are views of the dataset's (actions are
    rescaled to ``[-1, 1]`` only when the action space is not already that box), and the torch
    tensors used for sampling share their memory on the CPU. The :class:`DatasetConstraint` holds
    the one copy of the data that the KD-tree needs (the keys). ``add()`` is refused: the data are fixed.

    :param dataset: the offline dataset
    :param observation_space: the environment's observation space
    :param action_space: the environment's action space
    :param device: PyTorch device of the sampled tensors
    :param constraint: a ready :class:`DatasetConstraint`, or ``None`` to build one with ``constraint_kwargs``
    :param constraint_kwargs: arguments of :class:`DatasetConstraint` (``beta``, ``epsilon``, ...)
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        device: th.device | str = "auto",
        constraint: DatasetConstraint | None = None,
        constraint_kwargs: dict[str, Any] | None = None,
    ) -> None:
        dataset.check_spaces(observation_space, action_space)
        # BaseBuffer's constructor only stores sizes; ReplayBuffer's would allocate the whole buffer.
        super(ReplayBuffer, self).__init__(len(dataset), observation_space, action_space, device, n_envs=1)
        self.dataset = dataset
        self.optimize_memory_usage = False
        self.handle_timeout_termination = True
        self.constraint = constraint or DatasetConstraint(dataset, action_space=action_space, **(constraint_kwargs or {}))
        n = len(dataset)
        scaled_actions = self.constraint.scaled_actions
        # SB3 layout (buffer_size, n_envs, ...) as views of the dataset arrays.
        self.observations = dataset.observations.reshape(n, 1, -1)
        self.next_observations = dataset.next_observations.reshape(n, 1, -1)
        self.actions = scaled_actions.reshape(n, 1, -1)
        self.rewards = dataset.rewards.reshape(n, 1)
        self.dones = (dataset.terminals | dataset.timeouts).reshape(n, 1)
        self.timeouts = dataset.timeouts.reshape(n, 1)
        self.pos = 0
        self.full = True
        self.next_state_indices = dataset.next_state_indices()
        self._tensors: dict[str, th.Tensor] = {
            "observations": th.as_tensor(dataset.observations, device=self.device),
            "next_observations": th.as_tensor(dataset.next_observations, device=self.device),
            "actions": th.as_tensor(scaled_actions, device=self.device),
            "rewards": th.as_tensor(dataset.rewards, device=self.device).reshape(-1, 1),
            "dones": th.as_tensor(dataset.terminals & ~dataset.timeouts, device=self.device).float().reshape(-1, 1),
            "next_indices": th.as_tensor(self.next_state_indices, device=self.device),
        }
        self._generator = th.Generator(device="cpu")
        self._generator.seed()

    def seed(self, seed: int | None) -> None:
        """Seed the sampling generator (``None`` draws a random seed)."""
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def add(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("DatasetConstraintReplayBuffer holds a fixed offline dataset: add() is not supported.")

    def size(self) -> int:
        return self.buffer_size

    def sample_indices(self, batch_size: int) -> th.Tensor:
        """Uniformly sampled dataset indices, ``(batch_size,)``."""
        return th.randint(0, self.buffer_size, (batch_size,), generator=self._generator).to(self.device)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DatasetConstraintSamples:  # type: ignore[override]
        """A uniform batch of dataset transitions (``env`` normalisation is not supported offline)."""
        if env is not None:
            raise ValueError("VecNormalize is not supported offline: observations are normalised inside the policy.")
        return self.get_samples(self.sample_indices(batch_size))

    def get_samples(self, indices: th.Tensor) -> DatasetConstraintSamples:
        """The transitions at the given dataset indices."""
        t = self._tensors
        return DatasetConstraintSamples(
            observations=t["observations"][indices],
            actions=t["actions"][indices],
            next_observations=t["next_observations"][indices],
            dones=t["dones"][indices],
            rewards=t["rewards"][indices],
            indices=indices,
            next_indices=t["next_indices"][indices],
        )

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DatasetConstraintSamples:  # type: ignore[override]
        return self.get_samples(th.as_tensor(batch_inds, device=self.device))
