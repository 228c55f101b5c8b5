"""How the exact search of a training step grows with the dataset: 100k, 1M and 10M keys (issue 17).

For each size and key shape (Hopper's 11 + 3 = 14 dimensions, HalfCheetah's and Walker2d's 17 + 6 = 23),
a synthetic dataset of trajectories on a low-dimensional manifold (locomotion data is a gait, not a cloud):
a smooth 4-d latent walk ``z_t`` per episode of 1000 steps, states ``tanh(W z) + 0.05 noise``, actions
``tanh(V z) + 0.3 noise`` clipped to the box. Then the queries of one DCRL_DFG step with the default lower
bound, through the package's own calls (``candidate_bounds`` then ``refine``, as
``sb3_dcrl.common.distances`` does):

- 256 ``(s_i, pi(s_i))`` and 256 ``(s'_i, a')``, the policy near the data (dataset action + N(0, 0.1));
- 256 lower-bound pairs: states ``s_i + sigma std xi`` and actions ``pi(s_i) + sigma xi`` on the ladder
  ``sigma in (0, 1/8, 1/4, 1/2, 1)``, clipped at ``d_max`` (their cost is exact).

Reported per size: setup seconds (KD-tree, epsilon calibration, candidate lists), milliseconds per batch
of each query group, the share certified, and peak RSS against the raw keys. With ``--real`` the same
queries run on a real dataset file too, to see how far the synthetic data is from it.

The candidate lists (K = 32 nearest states of each dataset state) take ``N`` K-NN queries to build; above
``--full-lists`` keys only the rows of the states drawn for the queries are built (the rest are never
read), so that the 10M runs measure the step and not a build that a real run does once.

    python scripts/search_growth.py --sizes 100000 1000000 10000000 --out docs/_static/search_growth.json
"""

from __future__ import annotations

import argparse
import json
import resource
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
from pykdtree.kdtree import KDTree

from sb3_dcrl.common.constraint import DatasetConstraint, set_kdtree_threads
from sb3_dcrl.datasets import OfflineDataset, load_dataset

SHAPES = {"hopper-like (14-d keys)": (11, 3), "halfcheetah/walker2d-like (23-d keys)": (17, 6)}
LADDER = np.array([0.0, 0.125, 0.25, 0.5, 1.0], dtype=np.float32)


def synthetic_dataset(n: int, obs_dim: int, action_dim: int, seed: int = 0) -> OfflineDataset:
    """Trajectories on a 4-d manifold (see the module), in chunks to bound the memory."""
    rng = np.random.default_rng(seed)
    w = rng.normal(0, 0.8, (4, obs_dim)).astype(np.float32)
    v = rng.normal(0, 0.8, (4, action_dim)).astype(np.float32)
    obs = np.empty((n, obs_dim), dtype=np.float32)
    actions = np.empty((n, action_dim), dtype=np.float32)
    episode = 1000
    for lo in range(0, n, 1_000_000):
        m = min(1_000_000, n - lo)
        steps = rng.normal(0, 0.05, (m, 4)).astype(np.float32)
        steps[::episode] = rng.normal(0, 1.0, (len(steps[::episode]), 4))  # each episode starts anew
        # A walk that restarts every episode: cumulative sums, less the sum up to each episode's start.
        z = np.cumsum(steps, axis=0)
        starts = np.repeat(z[::episode] - steps[::episode], episode, axis=0)[:m]
        z -= starts
        obs[lo : lo + m] = np.tanh(z @ w) + rng.normal(0, 0.05, (m, obs_dim)).astype(np.float32)
        actions[lo : lo + m] = np.clip(np.tanh(z @ v) + rng.normal(0, 0.3, (m, action_dim)), -1, 1)
    zeros = np.zeros(n, dtype=np.float32)
    return OfflineDataset(obs, actions, zeros, obs, zeros.astype(bool), zeros.astype(bool))


def build_constraint(data: OfflineDataset, pool: np.ndarray, full_lists: int) -> tuple[DatasetConstraint, dict]:
    """The constraint with K = 32 lists (all rows, or only the ``pool`` rows above ``full_lists`` keys)."""
    start = time.perf_counter()
    full = len(data) <= full_lists
    constraint = DatasetConstraint(data, candidate_neighbours=32 if full else 0, search="kdtree")
    setup = {"constraint_seconds": time.perf_counter() - start, "lists": "all rows" if full else f"{len(pool)} rows"}
    if not full:
        start = time.perf_counter()
        states = np.ascontiguousarray(constraint.dataset_keys[:, : data.obs_dim])
        set_kdtree_threads(2)
        dist, idx = KDTree(states).query(states[pool], k=32)
        set_kdtree_threads(1)
        index = np.zeros((len(data), 32), dtype=np.int32)
        radius = np.zeros(len(data), dtype=np.float32)  # radius 0: a row never built certifies nothing
        index[pool], radius[pool] = idx, dist[:, -1]
        constraint.neighbour_index, constraint.neighbour_radius = index, radius
        constraint.candidate_neighbours = 32
        constraint._torch_cache.clear()
        setup["pool_lists_seconds"] = time.perf_counter() - start
    return constraint, setup


def time_queries(constraint: DatasetConstraint, data: OfflineDataset, pool: np.ndarray, batches: int, seed: int) -> dict:
    """Milliseconds per batch of each query group, and their certified shares."""
    rng = np.random.default_rng(seed)
    timings: dict[str, list[float]] = {"policy_and_next": [], "lower_bound": []}
    certified: dict[str, list[float]] = {"policy_and_next": [], "lower_bound": []}
    std = constraint.obs_std
    for _ in range(batches):
        idx = rng.choice(pool, 512)
        actions = np.clip(constraint.scaled_actions[idx] + rng.normal(0, 0.1, (512, data.action_dim)), -1, 1)
        actions_t = th.as_tensor(actions, dtype=th.float32)
        start = time.perf_counter()
        query = constraint.candidate_bounds(th.as_tensor(idx), actions_t)
        constraint.refine(*query)
        timings["policy_and_next"].append(time.perf_counter() - start)
        certified["policy_and_next"].append(float(query.certified.mean()))
        sigma = LADDER[np.arange(256) % len(LADDER)][:, None]
        obs = data.observations[idx[:256]] + sigma * std * rng.normal(size=(256, data.obs_dim)).astype(np.float32)
        bound_actions = np.clip(actions[:256] + sigma * rng.normal(size=(256, data.action_dim)), -1, 1)
        start = time.perf_counter()
        query = constraint.candidate_bounds(
            th.as_tensor(idx[:256]), th.as_tensor(bound_actions, dtype=th.float32), obs=th.as_tensor(obs, dtype=th.float32)
        )
        constraint.refine(*query, clip=constraint.d_max)
        timings["lower_bound"].append(time.perf_counter() - start)
        certified["lower_bound"].append(float(query.certified.mean()))
    return {
        **{f"{k}_ms": 1e3 * float(np.median(v)) for k, v in timings.items()},
        **{f"{k}_certified": float(np.mean(v)) for k, v in certified.items()},
    }


def measure(data: OfflineDataset, label: str, args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    pool = np.sort(rng.choice(len(data), min(len(data), 20_000), replace=False))
    constraint, setup = build_constraint(data, pool, args.full_lists)
    row = {"data": label, "keys": len(data), "key_dim": constraint.key_dim, **setup}
    row.update(time_queries(constraint, data, pool, args.batches, args.seed))
    row["keys_mib"] = constraint.dataset_keys.nbytes / 2**20
    row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000, 10_000_000])
    parser.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--full-lists", type=int, default=1_000_000, help="build every list up to this many keys")
    parser.add_argument("--real", nargs="*", default=[], help="dataset files to measure the same way")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = [measure(load_dataset(path), Path(path).stem, args) for path in args.real]
    for shape in args.shapes:
        for size in args.sizes:
            data = synthetic_dataset(size, *SHAPES[shape], seed=args.seed)
            rows.append(measure(data, f"synthetic {shape}", args))
            del data
    if args.out is not None:
        command = "python " + " ".join(shlex.quote(part) for part in sys.argv)
        args.out.write_text(json.dumps({"command": command, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
