"""Roll out a policy in environments and store the transitions: :func:`collect_dataset`.

One loop serves every dataset the package builds by rolling out a policy: the D4RL-style
datasets of :mod:`sb3_dcrl.datasets.generate`, the Go1 and toy car datasets, and the small
datasets of the benchmarks and tests. The environments are an :class:`EnvBatch`: any subset
of them can be stepped or reset, so a batch of ``gym.Env`` instances (:class:`GymEnvs`) and a
vectorised simulator (the toy car's :class:`~sb3_dcrl.envs.toy_car.ToyCarBatch`) run the same loop.

The policy is ``act(observations, episodes) -> actions``: a batch of observations, one row per
running environment, and the index of the episode each row belongs to (episodes are numbered
in the order they start), for policies with per-episode parameters.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from sb3_dcrl.datasets.offline import OfflineDataset

#: ``act(observations, episodes) -> actions``: ``(n, obs_dim)`` observations and the ``(n,)``
#: episode index of each row to ``(n, action_dim)`` actions in env units.
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: ``(observations, rewards, terminated, truncated, infos)`` of a batch step; ``infos`` maps a
#: key to one value per stepped environment.
BatchStep = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]


class EnvBatch(Protocol):
    """Environments stepped side by side, of which any subset can be stepped or reset."""

    #: Number of environments.
    num_envs: int

    def reset(self, index: np.ndarray, seeds: Sequence[int | None]) -> np.ndarray:
        """Reset the environments ``index`` (with ``seeds``, one per environment) and return their observations."""

    def step(self, index: np.ndarray, actions: np.ndarray) -> BatchStep:
        """Step the environments ``index`` with one row of ``actions`` each; a finished one is not reset."""

    def close(self) -> None:
        """Release the environments."""


class GymEnvs:
    """:class:`EnvBatch` over ``gym.Env`` instances, stepped one after another.

    :param envs: the environments; ``info`` dicts are dropped
    """

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        if not envs:
            raise ValueError("GymEnvs needs at least one environment.")
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self._action_shape = self.envs[0].action_space.shape

    def reset(self, index: np.ndarray, seeds: Sequence[int | None]) -> np.ndarray:
        return np.stack([self.envs[i].reset(seed=seed)[0] for i, seed in zip(index, seeds, strict=True)])

    def step(self, index: np.ndarray, actions: np.ndarray) -> BatchStep:
        results = [self.envs[i].step(action.reshape(self._action_shape)) for i, action in zip(index, actions, strict=True)]
        obs, rewards, terminated, truncated, _ = zip(*results, strict=True)
        return np.stack(obs), np.array(rewards), np.array(terminated, dtype=bool), np.array(truncated, dtype=bool), {}

    def close(self) -> None:
        for env in self.envs:
            env.close()


def as_env_batch(env: EnvBatch | gym.Env | Sequence[gym.Env]) -> EnvBatch:
    """``env`` as an :class:`EnvBatch`: a ``gym.Env`` or a sequence of them in :class:`GymEnvs`, an
    :class:`EnvBatch` as is."""
    if isinstance(env, gym.Env):
        return GymEnvs([env])
    if isinstance(env, gym.vector.VectorEnv):
        raise TypeError("A gymnasium VectorEnv resets its environments itself; pass a list of gym.Env instead.")
    if isinstance(env, Sequence):
        return GymEnvs(env)
    return env


@dataclasses.dataclass
class Rollout:
    """The episodes of :func:`rollout`, stored one after another.

    Per transition: ``observations``, ``actions``, ``rewards``, ``next_observations``,
    ``terminals``, ``timeouts`` and the requested ``infos``. Per episode: ``episode_ids`` (the
    order in which the episodes started), ``episode_starts`` and ``episode_lengths``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    infos: dict[str, np.ndarray]
    episode_ids: np.ndarray
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    last_episode_cut: bool
    time_limit_hit: bool

    def episode_sums(self, values: np.ndarray) -> np.ndarray:
        """Per-episode sums of a per-transition array (e.g. ``rewards``: the returns)."""
        return np.add.reduceat(np.asarray(values, dtype=np.float64), self.episode_starts)

    def to_dataset(self, metadata: dict[str, Any] | None = None) -> OfflineDataset:
        """The transitions as an :class:`OfflineDataset`; ``metadata`` gains ``last_episode_cut``
        (and ``time_limit_hit`` when the time limit stopped the collection)."""
        meta = dict(metadata or {})
        meta["last_episode_cut"] = self.last_episode_cut
        if self.time_limit_hit:
            meta["time_limit_hit"] = True
        return OfflineDataset(
            self.observations,
            self.actions,
            self.rewards,
            self.next_observations,
            self.terminals,
            self.timeouts,
            metadata=meta,
        )


def rollout(
    envs: EnvBatch | gym.Env | Sequence[gym.Env],
    act: ActFn,
    n_transitions: int | None = None,
    n_episodes: int | None = None,
    seed: int | None = None,
    reset_seed: Callable[[int, int], int | None] | None = None,
    info_keys: Sequence[str] = (),
    order: str = "finish",
    progress_bar: bool = False,
    desc: str | None = None,
    time_limit_s: float | None = None,
    close: bool = True,
) -> Rollout:
    """Run ``act`` in ``envs`` until a transition or episode budget is met; see :func:`collect_dataset`.

    :param info_keys: ``infos`` keys of the :class:`EnvBatch` to keep per transition
    :param order: ``"finish"`` stores the episodes in the order they end, ``"episode"`` in the
        order they start
    :param close: close the environments at the end
    :return: the episodes and the requested infos
    """
    batch = as_env_batch(envs)
    if n_transitions is None and n_episodes is None:
        raise ValueError("rollout() needs n_transitions or n_episodes.")
    for name, value in (("n_transitions", n_transitions), ("n_episodes", n_episodes)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}.")
    if order not in ("finish", "episode"):
        raise ValueError(f"order must be 'finish' or 'episode', got {order!r}.")
    n_envs = batch.num_envs
    if reset_seed is None:

        def reset_seed(slot: int, episode: int) -> int | None:
            # Each environment's first episode is seeded, the later ones continue its random stream.
            return None if seed is None or episode >= n_envs else seed + episode

    started = n_envs if n_episodes is None else min(n_envs, n_episodes)
    active = np.arange(started)
    episode = active.copy()  # the episode each slot runs
    length = np.zeros(n_envs, dtype=np.int64)
    obs = np.asarray(batch.reset(active, [reset_seed(int(i), int(i)) for i in active]))
    obs = np.concatenate([obs, np.zeros((n_envs - started, *obs.shape[1:]), dtype=obs.dtype)])
    steps: list[tuple[Any, ...]] = []
    finished: dict[int, int] = {}  # episode -> transitions kept, in the order the episodes end
    stored, last_cut, time_limit_hit = 0, False, False
    deadline = None if time_limit_s is None else time.perf_counter() + time_limit_s
    total = n_transitions if n_transitions is not None else n_episodes
    bar = tqdm(total=total, desc=desc, unit="step" if n_transitions else "episode", disable=not progress_bar, smoothing=0.05)
    try:
        while len(active):
            actions = np.asarray(act(obs[active], episode[active]))
            next_obs, rewards, terminated, truncated, infos = batch.step(active, actions)
            terminated = np.asarray(terminated, dtype=bool)
            truncated = np.asarray(truncated, dtype=bool)
            record = (episode[active], length[active], obs[active], actions, rewards, next_obs, terminated, truncated)
            steps.append((*record, *(np.asarray(infos[key]) for key in info_keys)))
            length[active] += 1
            obs[active] = next_obs
            done = terminated | truncated
            if n_transitions is not None and n_envs == 1 and stored + length[active[0]] >= n_transitions:
                done[0] = True  # one env: stop at the budget instead of running the episode to its end
            keep = np.ones(len(active), dtype=bool)
            for k in np.flatnonzero(done):
                slot = active[k]
                take = int(length[slot]) if n_transitions is None else min(int(length[slot]), n_transitions - stored)
                cut = take < length[slot] or not (terminated[k] or truncated[k])
                last_cut = last_cut or cut
                finished[int(episode[slot])] = take
                stored += take
                bar.update(take if n_transitions is not None else 1)
                if n_transitions is not None and stored >= n_transitions:
                    break
                if n_episodes is None or started < n_episodes:
                    episode[slot], length[slot] = started, 0
                    obs[slot] = batch.reset(np.array([slot]), [reset_seed(int(slot), started)])[0]
                    started += 1
                else:
                    keep[k] = False
            if n_transitions is not None and stored >= n_transitions:
                break
            active = active[keep]
            if deadline is not None and finished and time.perf_counter() > deadline:
                time_limit_hit = n_transitions is not None and stored < n_transitions
                break
    finally:
        bar.close()
        if close:
            batch.close()
    return _assemble(steps, finished, len(info_keys), info_keys, order, last_cut, time_limit_hit)


def _assemble(
    steps: list[tuple[Any, ...]],
    finished: dict[int, int],
    n_infos: int,
    info_keys: Sequence[str],
    order: str,
    last_cut: bool,
    time_limit_hit: bool,
) -> Rollout:
    """Keep the first ``finished[e]`` steps of each finished episode ``e`` and store the episodes contiguously."""
    columns = [np.concatenate([step[j] for step in steps]) for j in range(8 + n_infos)]
    episode, step_index = columns[0], columns[1]
    ids = np.array(list(finished) if order == "finish" else sorted(finished), dtype=np.int64)
    rank = np.full(int(episode.max()) + 1, -1, dtype=np.int64)
    rank[ids] = np.arange(len(ids))
    takes = np.zeros_like(rank)
    takes[ids] = [finished[int(e)] for e in ids]
    kept = np.flatnonzero((rank[episode] >= 0) & (step_index < takes[episode]))
    rows = kept[np.argsort(rank[episode[kept]], kind="stable")]
    obs, actions, rewards, next_obs, terminated, truncated = (column[rows] for column in columns[2:8])
    lengths = takes[ids]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    # A step that both terminates and truncates is a termination (no bootstrapping).
    timeouts = truncated & ~terminated
    last = starts + lengths - 1
    # An episode cut by the budget ends with a time-out.
    timeouts[last] |= ~terminated[last] & ~truncated[last]
    return Rollout(
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=next_obs,
        terminals=terminated,
        timeouts=timeouts,
        infos={key: columns[8 + j][rows] for j, key in enumerate(info_keys)},
        episode_ids=ids,
        episode_starts=starts,
        episode_lengths=lengths,
        last_episode_cut=last_cut,
        time_limit_hit=time_limit_hit,
    )


def collect_dataset(
    env: EnvBatch | gym.Env | Sequence[gym.Env],
    act: ActFn,
    n_transitions: int | None = None,
    n_episodes: int | None = None,
    metadata: dict[str, Any] | None = None,
    **kwargs: Any,
) -> OfflineDataset:
    """Roll out ``act`` in ``env`` and return the transitions as an :class:`OfflineDataset`.

    With ``n_transitions``, the collection stops once the finished episodes hold that many
    transitions: the episode that crosses the budget is cut to fit and ends with a time-out,
    episodes still running in other environments are dropped. With one environment it stops
    after exactly ``n_transitions`` steps (the same data). With ``n_episodes``, each of that many
    episodes runs to its end; a finished environment is reset only while episodes remain to start.
    Episodes are stored one after another, in the order they end.

    :param env: a ``gym.Env``, a sequence of them stepped side by side (one batched ``act`` call
        per step), or an :class:`EnvBatch`
    :param act: ``act(observations, episodes) -> actions``, see :data:`ActFn`
    :param n_transitions: transition budget
    :param n_episodes: episode budget (when both are given, the first reached stops)
    :param metadata: the dataset's metadata; ``last_episode_cut`` (and ``time_limit_hit``) is added
    :param kwargs: the other arguments of :func:`rollout`: ``seed`` (environment ``i``'s first
        episode is reset with ``seed + i``, later ones unseeded), ``reset_seed(env_index, episode)``
        instead of that rule, ``progress_bar``, ``desc``, ``time_limit_s`` (stop after that many
        seconds with the finished episodes) and ``close``
    """
    return rollout(env, act, n_transitions, n_episodes, **kwargs).to_dataset(metadata)
