"""``python -m sb3_dcrl``: train a DCRL model offline on a dataset, evaluate it and save it.

The defaults are the package's embedded task, which needs no download: DCRL_DFG on the
synthetic ``toycar-p50`` dataset of ``ToyCarTracking-v0``.

    python -m sb3_dcrl                                   # toy car, defaults
    python -m sb3_dcrl --env Hopper-v5 --dataset hopper-medium-v5 --steps 100000
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

ALGORITHMS = ("dcrl_dfg", "dcrl_dfi")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_dcrl", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--algo", choices=ALGORITHMS, default="dcrl_dfg")
    parser.add_argument("--env", default="ToyCarTracking-v0", help="gymnasium env id (spaces and evaluation)")
    parser.add_argument("--dataset", default="toycar-p50", help="registered name, .hdf5/.npz path or minari:<id>")
    parser.add_argument("--steps", type=int, default=10_000, help="gradient steps")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on 2 cores, see docs)")
    parser.add_argument(
        "--save",
        type=Path,
        default=Path("runs/dcrl_model"),
        help="where to save the zip (an existing file is kept: the model then goes to <name>_1.zip, ...)",
    )
    parser.add_argument(
        "--hyperparams", type=json.loads, default={}, help="extra algorithm arguments as JSON, e.g. '{\"beta\": 1.0}'"
    )
    parser.add_argument("--verbose", type=int, default=1)
    return parser.parse_args(argv)


def free_zip_path(path: Path) -> Path:
    """``path`` as a ``.zip``, or, when that file exists, the first free ``<stem>_<n>.zip`` beside it:
    a rerun never overwrites an earlier model."""
    target = path.with_suffix(".zip")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.stem}_{n}.zip")
        n += 1
    return target


def main(argv: list[str] | None = None) -> None:
    import sb3_dcrl
    from sb3_dcrl.datasets import load_dataset

    args = parse_args(argv)
    th.set_num_threads(args.threads)
    algo_class = getattr(sb3_dcrl, args.algo.upper())
    data = load_dataset(args.dataset)
    print(f"dataset {args.dataset}: {data}")
    env = gym.make(args.env)
    model = algo_class("MlpPolicy", env, dataset=data, seed=args.seed, verbose=args.verbose, **args.hyperparams)
    model.learn(args.steps, log_interval=max(1, args.steps // 5), progress_bar=True)
    save_path = free_zip_path(args.save)
    save_path.parent.mkdir(parents=True, exist_ok=True)
    model.save(save_path)
    eval_env = gym.make(args.env)
    eval_env.reset(seed=args.seed + 10_000)
    returns, lengths = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, return_episode_rewards=True)
    dataset_returns = data.episode_returns()
    print(
        f"evaluation over {args.eval_episodes} episodes: return {np.mean(returns):.2f} ± {np.std(returns):.2f} "
        f"(dataset episodes: {dataset_returns.mean():.2f} ± {dataset_returns.std():.2f}), "
        f"mean length {np.mean(lengths):.1f}"
    )
    print(f"model saved to {save_path}")


if __name__ == "__main__":
    main()
