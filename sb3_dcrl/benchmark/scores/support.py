"""How far a finished run's policy strays from the data: its out-of-distribution rate at the end of training.

Measured from a run's last checkpoint, after training, by the same rule for every in-package algorithm:
one :class:`~sb3_dcrl.common.constraint.DatasetConstraint` with the package defaults (``beta = 2``,
``epsilon`` the 90th percentile of the dataset's leave-one-out distances), so that DCRL-DFG, its PRDC
ablation and BC are judged on one scale. Two rates, each the share of pairs with ``d(s, pi(s)) > epsilon``
(exact distances):

- ``ood_rate``: at a fixed sample of dataset states, the quantity DCRL-DFG logs as ``train/ood_rate``;
- ``ood_rate_visited``: at the states the deterministic policy visits in a few evaluation episodes, which
  includes the states it reaches by leaving the data.

The d3rlpy peers' models live in another Python and are not measured here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sb3_dcrl.benchmark import peers

#: the file of a run folder holding its measurement
SUPPORT_FILE = peers.SUPPORT_FILE
#: dataset states drawn (seeded) for ``ood_rate``
SUPPORT_STATES = 10_000
#: evaluation episodes of ``ood_rate_visited``: one policy's per-episode rates spread by up to 0.2 (sd), so that
#: the mean of 5 episodes moved by up to 0.1 between reset seeds (docs/benchmarks.md, the drift screen)
SUPPORT_EPISODES = 20


def measure_support(
    folder: str | Path,
    class_name: str,
    env_id: str,
    data: Any,
    states: int = SUPPORT_STATES,
    episodes: int = SUPPORT_EPISODES,
    seed: int = 0,
) -> dict[str, Any]:
    """The out-of-distribution rates of the policy in a run folder's last checkpoint (see the module).

    :param folder: a run folder with a checkpoint (``checkpoint.json``)
    :param class_name: the in-package class of the run (e.g. ``"DCRL_DFG"``, ``"BehaviorCloning"``)
    :param env_id: the environment of the evaluation episodes
    :param data: the run's dataset (an ``OfflineDataset``)
    :param states: dataset states drawn for ``ood_rate``
    :param episodes: evaluation episodes for ``ood_rate_visited``
    :param seed: seed of the state sample and of the episodes' resets
    :raises FileNotFoundError: when the folder has no checkpoint
    """
    import gymnasium as gym

    from sb3_dcrl.benchmark.scores.store import load_in_package
    from sb3_dcrl.common.constraint import DatasetConstraint
    from sb3_dcrl.datasets.collect import rollout

    checkpoint = peers.read_checkpoint(folder)
    if checkpoint is None:
        raise FileNotFoundError(f"{folder} has no checkpoint to measure.")
    env = gym.make(env_id)
    model = load_in_package(class_name, checkpoint["prefix"], env, data)
    constraint = DatasetConstraint(data, action_space=env.action_space)  # type: ignore[arg-type]

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(model.predict(obs, deterministic=True)[0], dtype=np.float32).reshape(len(obs), -1)

    rng = np.random.default_rng(seed)
    drawn = np.sort(rng.choice(len(data), size=min(states, len(data)), replace=False))
    obs = data.observations[drawn]
    distance = constraint.distance(obs, act(obs))
    # The pairs the policy visits: each episode reset with its own seed, the actions it took.
    run = rollout(env, lambda obs, _episodes: act(obs), n_episodes=episodes, reset_seed=lambda _slot, i: seed + i)
    visited_distance = constraint.distance(run.observations, run.actions)
    return {
        "step": checkpoint["step"],
        "epsilon": constraint.epsilon,
        "ood_rate": float((distance > constraint.epsilon).mean()),
        "mean_distance": float(distance.mean()),
        "states": len(drawn),
        "ood_rate_visited": float((visited_distance > constraint.epsilon).mean()),
        "mean_distance_visited": float(visited_distance.mean()),
        "visited_pairs": len(run.observations),
        "episodes": episodes,
    }


def write_support(folder: str | Path, class_name: str, env_id: str, data: Any) -> dict[str, Any]:
    """Measure a run folder (:func:`measure_support`) and store the result in its :data:`SUPPORT_FILE`."""
    support = measure_support(folder, class_name, env_id, data)
    peers.write_atomically(Path(folder) / SUPPORT_FILE, json.dumps(support, indent=1))
    return support


def read_support(folder: str | Path) -> dict[str, Any] | None:
    """A run folder's stored measurement, or ``None`` when it has none, or one over another number of episodes
    than :data:`SUPPORT_EPISODES` (``scores --support`` measures it again)."""
    path = Path(folder) / SUPPORT_FILE
    if not path.exists():
        return None
    support: dict[str, Any] = json.loads(path.read_text())
    return support if support.get("episodes") == SUPPORT_EPISODES else None
