"""Locomotion metrics of the Go1 envs and the evaluation of a policy on ``Go1-v0`` and its variants.

The metrics follow the robot experiment of the method: **stability** (fall rate, base roll and
pitch RMS), **effectiveness** (velocity-tracking error, distance walked), **generalisation** (the
same on the variants, which no dataset contains) and **dataset-constraint safety** (the fraction
of the policy's actions that are out of distribution, ``h(s, a) > 0``, by the exact
nearest-neighbour distance of the dataset constraint).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

#: The envs of the generalisation test: the training env first, then the variants.
GO1_ENV_IDS = ("Go1-v0", "Go1Rough-v0", "Go1Slope-v0", "Go1LowFriction-v0", "Go1Payload-v0")

#: Metric names, in the order of :func:`metrics_table`.
METRIC_NAMES = (
    "fall_rate",
    "roll_rms",
    "pitch_rms",
    "lin_vel_error",
    "yaw_rate_error",
    "forward_distance",
    "path_length",
    "episode_length",
    "episode_return",
    "ood_rate",
)


class PredictsActions(Protocol):
    """Anything with SB3's ``predict`` (an SB3 model, :class:`~sb3_dcrl.envs.go1.TrotController`, ...)."""

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]: ...


#: A cost ``h(obs, actions) -> (n,)`` of the dataset constraint; ``h > 0`` means out of distribution.
ConstraintCost = Callable[[np.ndarray, np.ndarray], np.ndarray]


def locomotion_metrics(
    episodes: Sequence[Sequence[Mapping[str, Any]]] | Sequence[Mapping[str, Any]],
    returns: Sequence[float] | None = None,
    ood_costs: Sequence[Sequence[float] | np.ndarray] | None = None,
) -> dict[str, float]:
    """Stability and effectiveness metrics from the step ``info`` dicts of a Go1 env.

    :param episodes: one list of step infos per episode (the infos returned by ``step()``, not
        the one of ``reset()``), or a single episode as one list
    :param returns: undiscounted return of each episode (optional)
    :param ood_costs: dataset-constraint cost ``h(s, a)`` of each step of each episode (optional)
    :return: ``n_episodes``; ``fall_rate`` (fraction of episodes that end in a fall);
        ``roll_rms`` and ``pitch_rms`` (rad, over all steps); ``lin_vel_error`` (m/s) and
        ``yaw_rate_error`` (rad/s), means over all steps; ``forward_distance``, ``path_length``
        (m) and ``episode_length`` (steps), means over episodes of their final values; and,
        when given, ``episode_return`` (mean) and ``ood_rate`` (fraction of steps with ``h > 0``)
    """
    if len(episodes) == 0:
        raise ValueError("locomotion_metrics() needs at least one episode.")
    episode_list: list[Sequence[Mapping[str, Any]]]
    if isinstance(episodes[0], Mapping):
        episode_list = [episodes]  # type: ignore[list-item]
    else:
        episode_list = list(episodes)  # type: ignore[arg-type]
    required = ("roll", "pitch", "lin_vel_error", "yaw_rate_error", "forward_distance", "path_length", "fallen")
    for index, episode in enumerate(episode_list):
        if len(episode) == 0:
            raise ValueError(f"Episode {index} has no steps.")
        missing = [key for key in required if key not in episode[0]]
        if missing:
            raise KeyError(f"Episode {index}: the step infos lack {missing}; are they infos of a Go1 env's step()?")

    def column(key: str) -> np.ndarray:
        return np.concatenate([[float(info[key]) for info in episode] for episode in episode_list])

    result: dict[str, float] = {
        "n_episodes": float(len(episode_list)),
        "fall_rate": float(np.mean([bool(episode[-1]["fallen"]) for episode in episode_list])),
        "roll_rms": float(np.sqrt(np.mean(column("roll") ** 2))),
        "pitch_rms": float(np.sqrt(np.mean(column("pitch") ** 2))),
        "lin_vel_error": float(np.mean(column("lin_vel_error"))),
        "yaw_rate_error": float(np.mean(column("yaw_rate_error"))),
        "forward_distance": float(np.mean([float(episode[-1]["forward_distance"]) for episode in episode_list])),
        "path_length": float(np.mean([float(episode[-1]["path_length"]) for episode in episode_list])),
        "episode_length": float(np.mean([len(episode) for episode in episode_list])),
    }
    if returns is not None:
        if len(returns) != len(episode_list):
            raise ValueError(f"Got {len(returns)} returns for {len(episode_list)} episodes.")
        result["episode_return"] = float(np.mean(returns))
    if ood_costs is not None:
        if len(ood_costs) != len(episode_list):
            raise ValueError(f"Got OOD costs for {len(ood_costs)} episodes, expected {len(episode_list)}.")
        costs = np.concatenate([np.asarray(c, dtype=np.float64).reshape(-1) for c in ood_costs])
        result["ood_rate"] = float(np.mean(costs > 0))
    return result


def evaluate_locomotion(
    policy: PredictsActions,
    env_id: str = "Go1-v0",
    n_episodes: int = 5,
    seed: int = 0,
    deterministic: bool = True,
    constraint_cost: ConstraintCost | None = None,
    env_kwargs: dict[str, Any] | None = None,
    progress_bar: bool = False,
) -> dict[str, float]:
    """Run ``policy`` for ``n_episodes`` on ``env_id`` and return :func:`locomotion_metrics`.

    Episode ``i`` is reset with seed ``seed + i``, so two policies see the same commands and
    terrains. With ``constraint_cost`` (e.g. the cost of the dataset constraint of a DCRL model,
    ``h(obs, actions)``, positive out of distribution) the result has ``ood_rate``.

    :param policy: anything with SB3's ``predict``
    :param env_id: a registered Go1 env id
    :param n_episodes: number of episodes
    :param seed: seed of the first episode
    :param deterministic: passed to ``predict``
    :param constraint_cost: ``h(obs (n, obs_dim), actions (n, act_dim)) -> (n,)``
    :param env_kwargs: extra keyword arguments of ``gym.make``
    :param progress_bar: show a tqdm bar over the episodes
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}.")
    env = gym.make(env_id, **(env_kwargs or {}))
    episodes: list[list[dict[str, Any]]] = []
    returns: list[float] = []
    costs: list[np.ndarray] = []
    try:
        for episode in tqdm(range(n_episodes), desc=env_id, disable=not progress_bar):
            obs, _ = env.reset(seed=seed + episode)
            infos: list[dict[str, Any]] = []
            observations, actions = [], []
            total, done = 0.0, False
            while not done:
                action, _ = policy.predict(obs, deterministic=deterministic)
                observations.append(obs)
                actions.append(action)
                obs, reward, terminated, truncated, info = env.step(action)
                infos.append(info)
                total += float(reward)
                done = terminated or truncated
            episodes.append(infos)
            returns.append(total)
            if constraint_cost is not None:
                costs.append(np.asarray(constraint_cost(np.asarray(observations), np.asarray(actions))).reshape(-1))
    finally:
        env.close()
    return locomotion_metrics(episodes, returns=returns, ood_costs=costs if constraint_cost is not None else None)


def evaluate_generalisation(
    policy: PredictsActions,
    env_ids: Sequence[str] = GO1_ENV_IDS,
    n_episodes: int = 5,
    seed: int = 0,
    deterministic: bool = True,
    constraint_cost: ConstraintCost | None = None,
    env_kwargs: dict[str, Any] | None = None,
    progress_bar: bool = False,
) -> dict[str, dict[str, float]]:
    """:func:`evaluate_locomotion` on each of ``env_ids`` (by default ``Go1-v0`` and its four variants)."""
    return {
        env_id: evaluate_locomotion(
            policy,
            env_id,
            n_episodes=n_episodes,
            seed=seed,
            deterministic=deterministic,
            constraint_cost=constraint_cost,
            env_kwargs=env_kwargs,
            progress_bar=progress_bar,
        )
        for env_id in env_ids
    }


def metrics_table(results: Mapping[str, Mapping[str, float]], digits: int = 3) -> str:
    """A Markdown table with one row per entry of ``results`` (e.g. env ids or policy names)."""
    names = [name for name in METRIC_NAMES if any(name in row for row in results.values())]
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key, row in results.items():
        cells = [_format(row[name], digits) if name in row else "" for name in names]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _format(value: float, digits: int) -> str:
    """``digits`` significant digits, without exponents for values of 1 or more (e.g. 1000, 7.88, 0.0314)."""
    if abs(value) >= 10 ** (digits - 1):
        return f"{value:.0f}"
    return f"{value:.{digits}g}" if abs(value) < 1 else f"{value:.{digits - 1 - int(np.floor(np.log10(abs(value))))}f}"
