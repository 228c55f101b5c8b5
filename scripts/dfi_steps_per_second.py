"""DCRL_DFI's gradient steps per second at two or more checkouts of the package, run in turn on the same data
(docs/dcrl_dfi.md, *Searching the lower-bound pairs*). Each checkout trains in its own process, after a warm-up
that lets the DFF grow where the searches it can skip are; rounds alternate the checkouts so that a change in
the machine's load falls on all of them.

    git worktree add /tmp/before <commit>
    python scripts/dfi_steps_per_second.py --checkouts /tmp/before . --dataset hopper-medium-v5.hdf5 --env Hopper-v5 \
        --warmup 3000 --steps 1500 --rounds 1 --out docs/_static/dfi_lower_bound_search.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def measure(checkout: str, dataset: str, env_id: str, warmup: int, steps: int, seed: int) -> dict:
    """Train one DCRL_DFI of ``checkout`` (its dynamics model fitted for 1 epoch: the step's cost is the same)."""
    sys.path.insert(0, str(Path(checkout).resolve()))
    import gymnasium as gym
    import torch as th

    import sb3_dcrl
    from sb3_dcrl import DCRL_DFI

    th.set_num_threads(1)
    model = DCRL_DFI("MlpPolicy", gym.make(env_id), dataset=dataset, dynamics_fit_kwargs={"max_epochs": 1}, seed=seed)
    model.learn(warmup + 1)  # the +1: the first rollout round and the fit happen before the clock
    model.reset_nn_timing()
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    return {
        "checkout": checkout,
        "package": str(Path(sb3_dcrl.__file__).parent),
        "steps_per_s": steps / seconds,
        "seconds": seconds,
        "nn_timing": {key: round(value, 3) for key, value in model.nn_timing.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkouts", nargs="+", required=True, help="folders holding a checkout of the package")
    parser.add_argument("--dataset", required=True, help="a dataset path or registered name")
    parser.add_argument("--env", required=True, help="the dataset's environment id")
    parser.add_argument("--warmup", type=int, default=3000, help="gradient steps before the clock starts")
    parser.add_argument("--steps", type=int, default=1500, help="gradient steps timed")
    parser.add_argument("--rounds", type=int, default=1, help="times each checkout is measured, alternating")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="JSON file of the measurements")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        print(json.dumps(measure(args.worker, args.dataset, args.env, args.warmup, args.steps, args.seed)))
        return
    rows = []
    for round_index in range(args.rounds):
        for checkout in args.checkouts:
            command = [sys.executable, __file__, "--worker", checkout, "--checkouts", checkout, "--dataset", args.dataset]
            command += ["--env", args.env, "--warmup", str(args.warmup), "--steps", str(args.steps), "--seed", str(args.seed)]
            output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            row = {"round": round_index, **json.loads(output.strip().splitlines()[-1])}
            rows.append(row)
            print(f"round {round_index} {checkout}: {row['steps_per_s']:.2f} steps/s", flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps({"command": sys.argv, "runs": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
