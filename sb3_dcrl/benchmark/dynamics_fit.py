"""Measure :class:`~sb3_dcrl.common.dynamics.EnsembleDynamicsModel` on a locomotion dataset.

Fits the ensemble with hold-out early stopping and reports the hold-out MSE, the time per
epoch, the number of epochs to the early stop and the throughput of ``step()`` on a large
batch. Without ``--dataset`` it first collects transitions from the environment with a
behavior policy plus Gaussian action noise (or a uniform random policy when no policy is given)::

    python -m sb3_dcrl.benchmark.dynamics_fit --env-id Hopper-v5 \\
        --policy /path/to/sac_hopper.zip --n-transitions 50000 --noise 0.2 --output result.json
    python -m sb3_dcrl.benchmark.dynamics_fit --dataset /path/to/hopper-medium.hdf5
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed
from tqdm.auto import tqdm

from sb3_dcrl.common.dynamics import EnsembleDynamicsModel
from sb3_dcrl.datasets import OfflineDataset, load_dataset, save_hdf5, save_npz


def collect(
    env_id: str,
    n_transitions: int,
    policy_path: str | None,
    noise: float,
    seed: int,
    policy_algo: str = "sac",
    progress_bar: bool = True,
) -> OfflineDataset:
    """Collect ``n_transitions`` from ``env_id`` with an SB3 policy plus N(0, noise²) action noise.

    :param env_id: gymnasium id
    :param n_transitions: number of transitions
    :param policy_path: SB3 zip (SAC, TD3, ...) loaded with ``stable_baselines3``; uniform random actions when ``None``
    :param noise: standard deviation of the Gaussian noise added to the policy's actions (action units)
    :param seed: seed of the environment and the noise
    :param policy_algo: the ``stable_baselines3`` algorithm class of ``policy_path`` (``"sac"``, ``"td3"``, ...)
    :param progress_bar: show a progress bar
    """
    env = gym.make(env_id)
    policy = None
    if policy_path is not None:
        import stable_baselines3

        algo_class = getattr(stable_baselines3, policy_algo.upper(), None)
        if algo_class is None:
            raise ValueError(f"Unknown stable_baselines3 algorithm '{policy_algo}' for the behavior policy.")
        policy = algo_class.load(policy_path, device="cpu")
    rng = np.random.default_rng(seed)
    if not isinstance(env.action_space, gym.spaces.Box):
        raise TypeError(f"{env_id} has a {type(env.action_space).__name__} action space; a Box is needed.")
    low, high = env.action_space.low, env.action_space.high
    fields: dict[str, list[Any]] = {k: [] for k in ("obs", "act", "rew", "next", "term", "trunc")}
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in tqdm(range(n_transitions), desc=f"Collecting {env_id}", disable=not progress_bar):
        if policy is None:
            action = env.action_space.sample()
        else:
            action, _ = policy.predict(obs, deterministic=True)
            action = np.clip(action + noise * rng.normal(size=action.shape), low, high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(fields, (obs, action, reward, next_obs, terminated, truncated), strict=True):
            fields[key].append(value)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return OfflineDataset(
        observations=np.array(fields["obs"]),
        actions=np.array(fields["act"]),
        rewards=np.array(fields["rew"]),
        next_observations=np.array(fields["next"]),
        terminals=np.array(fields["term"]),
        timeouts=np.array(fields["trunc"]),
        metadata={"env_id": env_id, "source": "sb3_dcrl.benchmark.dynamics_fit", "behavior_policy": policy_path},
    )


def measure(
    dataset: OfflineDataset,
    env_id: str | None,
    max_epochs: int | None,
    step_batch: int,
    device: str,
    seed: int,
    progress_bar: bool = True,
) -> dict[str, Any]:
    """Fit a default ensemble on ``dataset`` and time ``step()`` on ``step_batch`` dataset states."""
    set_random_seed(seed)
    model = EnsembleDynamicsModel(dataset.obs_dim, dataset.action_dim, termination=env_id, device=device)
    stats = model.fit(dataset, max_epochs=max_epochs, progress_bar=progress_bar)

    targets = np.concatenate([dataset.next_observations - dataset.observations, dataset.rewards[:, None]], axis=1)
    target_var = float(targets.var(axis=0).mean())
    idx = np.random.default_rng(seed).integers(len(dataset), size=step_batch)
    obs, actions = dataset.observations[idx], dataset.actions[idx]
    model.step(obs[:256], actions[:256])  # warm-up
    timings = []
    for _ in range(3):
        start = time.perf_counter()
        _, _, terminals, info = model.step(obs, actions)
        timings.append(time.perf_counter() - start)
    # Agreement of the predicted terminations with the dataset's on these (mostly training) pairs.
    term_agreement = float(np.mean(terminals == dataset.terminals[idx]))
    history = stats.pop("history")
    return {
        "dataset": repr(dataset),
        "device": str(model.device),
        "torch_threads": th.get_num_threads(),
        **stats,
        "target_var_mean": target_var,
        "elite_holdout_mse_normalised": stats["elite_holdout_mse"] / target_var,
        "holdout_mse_first_epoch": history["holdout_mse"][0],
        "step_batch": step_batch,
        "step_time_s": min(timings),
        "step_transitions_per_s": step_batch / min(timings),
        "step_penalty_mean": float(info["penalty"].mean()),
        "step_disagreement_mean": float(info["disagreement"].mean()),
        "step_terminal_rate": float(terminals.mean()),
        "dataset_terminal_rate": float(dataset.terminals[idx].mean()),
        "step_terminal_agreement": term_agreement,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point; prints the results as JSON."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", help="dataset to fit (path or registered name); collected when omitted")
    parser.add_argument("--env-id", default="Hopper-v5", help="environment (termination rule, collection)")
    parser.add_argument("--policy", help="SB3 zip used as behavior policy when collecting")
    parser.add_argument("--policy-algo", default="sac", help="stable_baselines3 algorithm of --policy")
    parser.add_argument("--noise", type=float, default=0.2, help="action noise std when collecting")
    parser.add_argument("--n-transitions", type=int, default=50_000, help="transitions to collect")
    parser.add_argument("--save-dataset", help="write the collected dataset to this .hdf5/.npz path")
    parser.add_argument("--max-epochs", type=int, default=None, help="cap on epochs (default: early stopping only)")
    parser.add_argument("--step-batch", type=int, default=50_000, help="batch size for the step() timing")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", help="also write the results to this JSON file")
    parser.add_argument("--no-progress-bar", action="store_true")
    args = parser.parse_args(argv)

    th.set_num_threads(args.threads)
    progress_bar = not args.no_progress_bar
    if args.dataset is not None:
        dataset = load_dataset(args.dataset)
        env_id = dataset.metadata.get("env_id", args.env_id)
    else:
        start = time.perf_counter()
        dataset = collect(args.env_id, args.n_transitions, args.policy, args.noise, args.seed, args.policy_algo, progress_bar)
        print(f"Collected {dataset} in {time.perf_counter() - start:.1f} s")
        env_id = args.env_id
        if args.save_dataset:
            save = save_npz if args.save_dataset.endswith(".npz") else save_hdf5
            save(dataset, args.save_dataset, overwrite=True)
    result: dict[str, Any] = {"env_id": env_id, "seed": args.seed, "arguments": vars(args)}
    result.update(measure(dataset, env_id, args.max_epochs, args.step_batch, args.device, args.seed, progress_bar))
    text = json.dumps(result, indent=2)
    print(text)
    if args.output:
        with open(args.output, "w") as file:
            file.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
