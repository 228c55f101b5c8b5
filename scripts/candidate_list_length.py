"""Certified fraction and bounded-search time against the candidate list length K (docs/benchmarks.md).

    python scripts/candidate_list_length.py DATASET.hdf5 MODEL.zip --env Hopper-v5 --lists 32 64

Queries as in a training step at the saved model's actions: 20 batches of 256 policy queries
(s_i, pi(s_i)) and 256 next-state queries (s_i+1, pi_target(s_i+1)), merged per batch; one thread.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th

from sb3_dcrl import DCRL_DFG
from sb3_dcrl.common.constraint import CandidateQuery, DatasetConstraint, set_kdtree_threads
from sb3_dcrl.datasets import load_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset")
    parser.add_argument("model")
    parser.add_argument("--env", required=True)
    parser.add_argument("--lists", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--batches", type=int, default=20)
    args = parser.parse_args()
    th.set_num_threads(1)
    data = load_dataset(args.dataset)
    model = DCRL_DFG.load(args.model, env=gym.make(args.env))
    rng = np.random.default_rng(0)
    batches = []
    for _ in range(args.batches):
        idx = rng.integers(0, len(data) - 1, 256)
        with th.no_grad():
            policy_actions = model.actor(th.as_tensor(data.observations[idx]))
            next_actions = model.actor_target(th.as_tensor(data.observations[idx + 1]))
        batches.append((th.as_tensor(idx), policy_actions, th.as_tensor(idx + 1), next_actions))
    for k in args.lists:
        start = time.perf_counter()
        constraint = DatasetConstraint(data, beta=model.beta, candidate_neighbours=k)
        setup = time.perf_counter() - start
        set_kdtree_threads(1)
        seconds, certified, total = 0.0, 0, 0
        for batch_idx, policy_actions, next_idx, next_actions in batches:
            first = constraint.candidate_bounds(batch_idx, policy_actions)
            second = constraint.candidate_bounds(next_idx, next_actions)
            merged = CandidateQuery(*(np.concatenate([a, b]) for a, b in zip(first, second)))
            start = time.perf_counter()
            constraint.refine(*merged)
            seconds += time.perf_counter() - start
            certified += int(merged.certified.sum())
            total += len(merged.certified)
        print(
            f"K {k}: setup {setup:.1f} s, certified {certified / total:.3f}, "
            f"bounded search {seconds / len(batches) * 1e3:.1f} ms per step ({total // len(batches)} queries)"
        )


if __name__ == "__main__":
    main()
