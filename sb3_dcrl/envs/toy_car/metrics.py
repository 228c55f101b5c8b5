"""Reference returns (uniform random policy and scripted expert), normalised scores and batched evaluation."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_dcrl.envs.toy_car.controller import scripted_action
from sb3_dcrl.envs.toy_car.dynamics import ToyCarConfig, sample_initial_states
from sb3_dcrl.envs.toy_car.env import batch_rollout


@functools.lru_cache(maxsize=8)
def reference_statistics(
    n_episodes: int = 500, seed: int = 12345, config: ToyCarConfig | None = None
) -> dict[str, dict[str, float]]:
    """Mean return, success rate, violation rate and episode length of the random policy and the expert.

    The random policy draws actions uniformly from ``[-1, 1]²``; the expert is
    :func:`scripted_action` with its defaults (target speed 1.5 m/s, no noise). Both start from
    the same ``n_episodes`` reset states.

    :param n_episodes: episodes per policy
    :param seed: seed of the reset states and of the random actions
    :param config: task constants
    :return: ``{"random": {...}, "expert": {...}}`` with keys ``return``, ``success_rate``,
        ``violation_rate`` and ``length``
    """
    config = config or ToyCarConfig()
    rng = np.random.default_rng(seed)
    starts = sample_initial_states(n_episodes, rng, config)
    runs = {
        "random": batch_rollout(starts, lambda obs, idx: rng.uniform(-1.0, 1.0, size=(len(obs), 2)), config),
        "expert": batch_rollout(starts, lambda obs, idx: scripted_action(obs, config=config), config),
    }
    return {
        key: {
            "return": float(run.episode_sums(run.rewards).mean()),
            "success_rate": float((run.episode_sums(run.infos["goal"]) > 0).mean()),
            "violation_rate": float((run.episode_sums(run.infos["cost"]) > 0).mean()),
            "length": float(run.episode_lengths.mean()),
        }
        for key, run in runs.items()
    }


def reference_returns(n_episodes: int = 500, seed: int = 12345, config: ToyCarConfig | None = None) -> dict[str, float]:
    """Mean returns of a uniform random policy and of the scripted expert, for normalised scores.

    See :func:`reference_statistics`. Scores: ``100·(R − random) / (expert − random)``.

    :return: ``{"random": ..., "expert": ...}``
    """
    stats = reference_statistics(n_episodes, seed, config)
    return {"random": stats["random"]["return"], "expert": stats["expert"]["return"]}


def normalized_score(episode_return: float | np.ndarray) -> float | np.ndarray:
    """``100·(R − random) / (expert − random)`` with :func:`reference_returns`."""
    ref = reference_returns()
    return 100.0 * (np.asarray(episode_return) - ref["random"]) / (ref["expert"] - ref["random"])


def evaluate_policy(
    policy: Callable[[np.ndarray], np.ndarray],
    n_episodes: int = 50,
    seed: int = 0,
    config: ToyCarConfig | None = None,
) -> dict[str, Any]:
    """Run ``n_episodes`` of the task at once with a batch policy and summarise them.

    The episodes are those of ``ToyCarTrackingEnv`` (same reset distribution, dynamics, reward and
    200-step limit) but all cars drive in parallel, so a policy is called once per time step with
    the observations of every car still running. ``policy`` is, for example,
    ``lambda obs: model.predict(obs, deterministic=True)[0]``.

    :param policy: maps ``(n, 5)`` observations to ``(n, 2)`` actions
    :param n_episodes: number of episodes
    :param seed: seed of the reset states
    :param config: task constants
    :return: ``return``, ``normalized_score``, ``success_rate``, ``violation_rate`` (episodes with a
        step outside the lane), ``cost_rate`` (steps outside the lane), ``length`` (means over
        episodes), plus ``observations`` and ``actions``: every pair the policy visited
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}.")
    config = config or ToyCarConfig()
    rng = np.random.default_rng(seed)
    run = batch_rollout(sample_initial_states(n_episodes, rng, config), lambda obs, idx: policy(obs), config)
    returns = run.episode_sums(run.rewards)
    return {
        "return": float(returns.mean()),
        "normalized_score": float(normalized_score(returns.mean())),
        "success_rate": float((run.episode_sums(run.infos["goal"]) > 0).mean()),
        "violation_rate": float((run.episode_sums(run.infos["cost"]) > 0).mean()),
        "cost_rate": float(run.infos["cost"].mean()),
        "length": float(run.episode_lengths.mean()),
        "observations": run.observations,
        "actions": run.actions.astype(np.float32),
    }
