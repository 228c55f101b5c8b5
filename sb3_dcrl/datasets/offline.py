"""The :class:`OfflineDataset` container: a fixed set of transitions plus metadata (see ``docs/datasets.md``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

#: Fields of a transition, in the order of the D4RL ``qlearning_dataset`` dictionary.
FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


class DatasetError(ValueError):
    """Raised when a dataset is malformed; the message names the offending field."""


@dataclasses.dataclass
class OfflineDataset:
    """A fixed dataset of transitions ``(s, a, r, s', terminal, timeout)``.

    Arrays are converted on construction to ``float32`` (observations, actions, rewards) and
    ``bool`` (terminals, timeouts) and validated: equal lengths, 2-D observations and actions,
    finite values. ``terminals`` marks a true termination (the MDP ended), ``timeouts`` a
    truncation (the episode was cut, bootstrapping continues). Transition ``i`` is the last of
    its episode when ``terminals[i] or timeouts[i]``.

    :param observations: ``(N, obs_dim)`` states ``s``
    :param actions: ``(N, action_dim)`` actions ``a``, in the environment's action units
    :param rewards: ``(N,)`` rewards ``r``
    :param next_observations: ``(N, obs_dim)`` next states ``s'``
    :param terminals: ``(N,)`` true terminations
    :param timeouts: ``(N,)`` time-limit truncations (all ``False`` when unknown)
    :param metadata: free-form information: ``env_id``, ``source``, ``behavior_policy``,
        ``ref_min_score`` / ``ref_max_score`` for normalised scores, ...
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.observations = _as_array("observations", self.observations, np.float32, ndim=2)
        self.actions = _as_array("actions", self.actions, np.float32, ndim=2)
        self.rewards = _as_array("rewards", self.rewards, np.float32, ndim=1)
        self.next_observations = _as_array("next_observations", self.next_observations, np.float32, ndim=2)
        self.terminals = _as_array("terminals", self.terminals, np.bool_, ndim=1)
        self.timeouts = _as_array("timeouts", self.timeouts, np.bool_, ndim=1)
        n = len(self.observations)
        for name in FIELDS:
            if len(getattr(self, name)) != n:
                raise DatasetError(
                    f"Length mismatch: field '{name}' has {len(getattr(self, name))} entries but 'observations' has {n}."
                )
        if n == 0:
            raise DatasetError("The dataset is empty: 'observations' has 0 entries.")
        if self.next_observations.shape[1] != self.observations.shape[1]:
            raise DatasetError(
                f"Shape mismatch: 'next_observations' has dimension {self.next_observations.shape[1]}, "
                f"'observations' has {self.observations.shape[1]}."
            )
        self.metadata = dict(self.metadata or {})

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return len(self.observations)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def episode_ends(self) -> np.ndarray:
        """Indices of the last transition of each episode (terminal, timeout, or the dataset end)."""
        ends = np.flatnonzero(self.terminals | self.timeouts)
        if len(ends) == 0 or ends[-1] != len(self) - 1:
            ends = np.append(ends, len(self) - 1)
        return ends

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode (the last one may be incomplete)."""
        ends = self.episode_ends
        cumulative = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        starts = np.concatenate([[0], ends[:-1] + 1])
        return cumulative[ends + 1] - cumulative[starts]

    def next_state_indices(self) -> np.ndarray:
        """For each transition ``i``, the index ``j`` with ``observations[j] == next_observations[i]``
        when that is the following transition of the same episode, else ``-1``."""
        n = len(self)
        nxt = np.full(n, -1, dtype=np.int64)
        if n > 1:
            same = np.all(self.observations[1:] == self.next_observations[:-1], axis=1)
            same &= ~(self.terminals[:-1] | self.timeouts[:-1])
            nxt[:-1][same] = np.arange(1, n)[same]
        return nxt

    # ------------------------------------------------------------------ validation
    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Raise :class:`DatasetError` if the dataset does not fit the environment's spaces."""
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise DatasetError(
                f"Only Box observation and action spaces are supported, got {observation_space} and {action_space}."
            )
        obs_dim = int(np.prod(observation_space.shape))
        act_dim = int(np.prod(action_space.shape))
        if self.obs_dim != obs_dim:
            raise DatasetError(
                f"Space mismatch: dataset 'observations' have dimension {self.obs_dim}, "
                f"the environment's observation space {observation_space.shape} has {obs_dim}."
            )
        if self.action_dim != act_dim:
            raise DatasetError(
                f"Space mismatch: dataset 'actions' have dimension {self.action_dim}, "
                f"the environment's action space {action_space.shape} has {act_dim}."
            )
        low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
        tol = 1e-4 * np.maximum(1.0, high - low)
        if np.any(self.actions < low - tol) or np.any(self.actions > high + tol):
            raise DatasetError(
                f"Space mismatch: dataset 'actions' lie in [{self.actions.min():.3g}, {self.actions.max():.3g}], "
                f"outside the environment's action space [{low.min():.3g}, {high.max():.3g}]."
            )

    # ------------------------------------------------------------------ helpers
    def to_dict(self) -> dict[str, np.ndarray]:
        """The arrays as a dictionary, with D4RL's key names."""
        return {name: getattr(self, name) for name in FIELDS}

    def subset(self, indices: np.ndarray | slice) -> OfflineDataset:
        """A new dataset holding the selected transitions (metadata copied)."""
        return OfflineDataset(**{name: getattr(self, name)[indices] for name in FIELDS}, metadata=dict(self.metadata))

    @classmethod
    def concatenate(cls, datasets: Sequence[OfflineDataset], metadata: dict[str, Any] | None = None) -> OfflineDataset:
        """Concatenate datasets (e.g. ``medium-expert`` = ``medium`` + ``expert``).

        The last transition of each part is marked as a time-out if it ends no episode, so
        episodes never run across a boundary.
        """
        if not datasets:
            raise DatasetError("concatenate() needs at least one dataset.")
        parts = []
        for data in datasets:
            timeouts = data.timeouts.copy()
            if not (data.terminals[-1] or timeouts[-1]):
                timeouts[-1] = True
            parts.append((data, timeouts))
        arrays = {name: np.concatenate([getattr(d, name) for d, _ in parts]) for name in FIELDS if name != "timeouts"}
        arrays["timeouts"] = np.concatenate([t for _, t in parts])
        meta = dict(datasets[0].metadata) if metadata is None else metadata
        return cls(**arrays, metadata=meta)

    def __repr__(self) -> str:
        env_id = self.metadata.get("env_id", "?")
        return (
            f"OfflineDataset(env_id={env_id!r}, transitions={len(self)}, obs_dim={self.obs_dim}, "
            f"action_dim={self.action_dim}, episodes={len(self.episode_ends)})"
        )


def _as_array(name: str, value: Any, dtype: type, ndim: int) -> np.ndarray:
    if value is None:
        raise DatasetError(f"Missing field '{name}'.")
    try:
        array = np.asarray(value)
    except Exception as exc:  # pragma: no cover - numpy gives good messages already
        raise DatasetError(f"Field '{name}' cannot be converted to an array: {exc}") from exc
    if ndim == 1 and array.ndim == 2 and array.shape[1] == 1:
        array = array[:, 0]
    if ndim == 2 and array.ndim == 1:
        array = array[:, None]
    if array.ndim != ndim:
        raise DatasetError(f"Field '{name}' must be {ndim}-D, got shape {array.shape}.")
    if dtype is np.bool_:
        if array.dtype != np.bool_:
            if np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
                raise DatasetError(f"Field '{name}' contains NaN or inf.")
            array = array.astype(np.bool_)
        return np.ascontiguousarray(array)
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
        raise DatasetError(f"Field '{name}' must be numeric, got dtype {array.dtype}.")
    array = np.ascontiguousarray(array, dtype=dtype)
    if not np.all(np.isfinite(array)):
        bad = int(np.sum(~np.isfinite(array)))
        raise DatasetError(f"Field '{name}' contains NaN or inf ({bad} values).")
    return array


def _jsonable(value: Any) -> Any:
    """``value`` with numpy arrays and scalars turned into lists and Python numbers, other objects into strings:
    what ``json.dumps`` accepts, for the metadata the dataset writers store."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)
