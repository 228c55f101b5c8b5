"""Would a per-state cache of the last exact k-NN certify a later query at the same state (docs/benchmarks.md)?

    python scripts/search_cache_certificate.py DATASET.hdf5 MODEL.zip --env Walker2d-v5 --lags 1000 4000

A dataset state is queried again, with the policy's newer action, every ``N / batch_size`` steps or so. If the
exact ``k + 1`` nearest keys of the earlier query ``q0`` were kept, every key outside the ``k`` nearest is at least
``R = d_(k+1)(q0)`` from ``q0``, hence at least ``R - |q - q0|`` from the new query ``q`` (triangle inequality): the
nearest of the kept keys is certified when it is that close. The script trains the saved model on for each lag
(the package's defaults) and counts, over sampled dataset states, the queries ``(s_i, pi(s_i))`` certified by that
cache, by the package's candidate lists, and by either; every certified distance is checked against the KD-tree.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure

from sb3_dcrl import DCRL_DFG
from sb3_dcrl.datasets import load_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset")
    parser.add_argument("model")
    parser.add_argument("--env", required=True)
    parser.add_argument("--lags", type=int, nargs="+", default=[1000, 4000], help="training steps between visits")
    parser.add_argument("--states", type=int, default=4000, help="dataset states sampled")
    parser.add_argument("--kept", type=int, nargs="+", default=[1, 4, 8, 16], help="k, the keys a cache keeps")
    args = parser.parse_args()
    th.set_num_threads(1)
    data = load_dataset(args.dataset)
    model = DCRL_DFG("MlpPolicy", gym.make(args.env), dataset=data, seed=0, policy_kwargs={"net_arch": [256, 256]})
    model.set_logger(configure(None, []))
    model.set_parameters(args.model, exact_match=True)
    constraint = model.constraint
    states = np.random.default_rng(0).choice(len(data), args.states, replace=False)
    obs = th.as_tensor(data.observations[states])

    def query_keys() -> tuple[th.Tensor, np.ndarray]:
        with th.no_grad():
            actions = model.actor(obs)
        keys = np.concatenate([constraint.dataset_keys[states, : constraint.obs_dim], actions.numpy()], axis=1)
        return actions, np.ascontiguousarray(keys, dtype=np.float32)

    _, first = query_keys()
    top = max(args.kept)
    first_dist, first_index = constraint.tree.query(first, k=top + 1)
    trained = 0
    print(
        "| steps between visits | median shift of the query | median distance | lists | "
        + " | ".join(f"cache of {k} | either (k = {k})" for k in args.kept)
        + " |"
    )
    print("|---:|---:|---:|---:|" + "---:|---:|" * len(args.kept))
    for lag in sorted(args.lags):
        model.learn(lag - trained, reset_num_timesteps=False)
        trained = lag
        actions, later = query_keys()
        shift = np.linalg.norm(later - first, axis=1)
        exact = constraint.tree.query(later, k=1)[0]
        lists = constraint.candidate_bounds(th.as_tensor(states), actions).certified
        shares = []
        for k in args.kept:
            kept_dist = np.linalg.norm(constraint.dataset_keys[first_index[:, :k]] - later[:, None, :], axis=2).min(axis=1)
            cached = kept_dist <= (first_dist[:, k] - shift) * (1 - 1e-5)
            assert np.allclose(kept_dist[cached], exact[cached], rtol=1e-4, atol=1e-6)
            shares += [cached.mean(), (cached | lists).mean()]
        print(
            f"| {lag} | {np.median(shift):.4f} | {np.median(exact):.4f} | {lists.mean():.3f} | "
            + " | ".join(f"{s:.3f}" for s in shares)
            + " |"
        )


if __name__ == "__main__":
    main()
