"""Replay buffers for offline training (docs/design.md).

- :class:`DatasetConstraintReplayBuffer`: the dataset itself, with its constraint;
- :class:`ModelRolloutBuffer`: a bounded FIFO of model-rollout transitions for DCRL-DFI. Unlike
  SB3's ``ReplayBuffer`` (numpy storage, one environment step per ``add``), model rollouts arrive in
  large batches already on the training device, so its storage is preallocated torch tensors on
  that device and ``add`` writes a whole batch. ``sample`` returns SB3's ``ReplayBufferSamples``,
  so a training step can mix real and model samples without caring where they came from.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import get_device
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

    def generator_state(self) -> th.Tensor:
        """State of the sampling generator (for a checkpoint)."""
        return self._generator.get_state()

    def set_generator_state(self, state: th.Tensor) -> None:
        """Restore the sampling generator's state from :meth:`generator_state`."""
        self._generator.set_state(state)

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


class ModelRolloutBuffer:
    """FIFO of model transitions ``(s, a, r, s', done)``; the oldest are overwritten when full.

    :param buffer_size: capacity in transitions
    :param observation_space: observation space (a flat ``Box``)
    :param action_space: action space (a flat ``Box``)
    :param device: torch device of the storage and of the samples
    :param extra_fields: further per-transition columns, name -> width (e.g. DCRL-DFI stores the
        exact distance of each model pair and the dataset index its branch started from); they are
        written by ``add(..., **extras)`` and returned by :meth:`sample_with_extras`
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        extra_fields: dict[str, int] | None = None,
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
        self.extra_fields = dict(extra_fields or {})
        self.extras = {name: zeros(width) for name, width in self.extra_fields.items()}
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

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions and the write position (tensors and numbers only), for a checkpoint."""
        n = self.size()
        columns = {"observations": self.observations, "actions": self.actions, "rewards": self.rewards}
        columns.update({"next_observations": self.next_observations, "dones": self.dones})
        columns.update({f"extra_{name}": values for name, values in self.extras.items()})
        return {"pos": self.pos, "full": self.full, "columns": {k: v[:n].clone() for k, v in columns.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (into a buffer of the same capacity and fields)."""
        targets = {"observations": self.observations, "actions": self.actions, "rewards": self.rewards}
        targets.update({"next_observations": self.next_observations, "dones": self.dones})
        targets.update({f"extra_{name}": values for name, values in self.extras.items()})
        if set(state["columns"]) != set(targets):
            raise ValueError(f"buffer state has columns {sorted(state['columns'])}, this buffer {sorted(targets)}.")
        for name, values in state["columns"].items():
            targets[name][: len(values)] = values.to(targets[name].device)
        self.pos, self.full = int(state["pos"]), bool(state["full"])

    def add(
        self,
        obs: np.ndarray | th.Tensor,
        actions: np.ndarray | th.Tensor,
        rewards: np.ndarray | th.Tensor,
        next_obs: np.ndarray | th.Tensor,
        dones: np.ndarray | th.Tensor,
        **extras: np.ndarray | th.Tensor,
    ) -> None:
        """Append a batch of ``N`` transitions (numpy or torch).

        :param obs: ``(N, obs_dim)``
        :param actions: ``(N, action_dim)``
        :param rewards: ``(N,)`` or ``(N, 1)``
        :param next_obs: ``(N, obs_dim)``
        :param dones: ``(N,)`` or ``(N, 1)``, true terminations (bool or float)
        :param extras: one array per extra field of the constructor, ``(N, width)``
        """
        if set(extras) != set(self.extra_fields):
            raise ValueError(f"add() needs exactly the extra fields {sorted(self.extra_fields)}, got {sorted(extras)}.")
        fields = {
            "obs": self._as_rows(obs, "obs", self.obs_dim),
            "actions": self._as_rows(actions, "actions", self.action_dim),
            "rewards": self._as_rows(rewards, "rewards", 1),
            "next_obs": self._as_rows(next_obs, "next_obs", self.obs_dim),
            "dones": self._as_rows(dones, "dones", 1),
            **{name: self._as_rows(value, name, self.extra_fields[name]) for name, value in extras.items()},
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
        storage = (
            self.observations,
            self.actions,
            self.rewards,
            self.next_observations,
            self.dones,
            *(self.extras[name] for name in extras),
        )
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
        return self.sample_with_extras(batch_size)[0]

    def sample_with_extras(self, batch_size: int) -> tuple[ReplayBufferSamples, dict[str, th.Tensor]]:
        """Like :meth:`sample`, plus the extra fields of the same transitions."""
        if self.size() == 0:
            raise RuntimeError("Cannot sample from an empty ModelRolloutBuffer: add model rollouts first.")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
        idx = th.randint(self.size(), (batch_size,), device=self.device)
        return self._samples(idx), {name: value[idx] for name, value in self.extras.items()}

    def _samples(self, idx: th.Tensor) -> ReplayBufferSamples:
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
