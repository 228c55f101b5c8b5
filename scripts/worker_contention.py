"""Whether the search worker slows DCRL_DFG's training loop through the GIL or through the hardware (issue 17).

The networks-only step of ``scripts/step_parts.py`` (batches searched beforehand) is timed in alternating rounds:
alone, beside a thread that runs the worker's real job (candidate bounds and exact search of stored draws,
``_bound_and_search``) without pause, and beside a forked process running the same job. A thread shares the
interpreter's lock with the loop, a process does not: if the loop is slower beside the thread than beside the
process, the lock costs the difference; if equally slow, the two cores' shared caches and memory do. SB3's TD3 is
timed in the same rounds, as the machine's yardstick.

    python scripts/worker_contention.py --dataset walker2d-medium-v5-1m.hdf5 --env Walker2d-v5 --init-model <zip>

Measured: docs/benchmarks.md (*Is it the GIL?*). Needs the ``fork`` start method (Linux).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import threading
import time
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from step_parts import replayed_model, td3_model, train_steps

from sb3_dcrl.common.distances import BatchDistances, BatchDraw
from sb3_dcrl.datasets import load_dataset


def run_jobs(search: BatchDistances, draws: list[BatchDraw], stop: threading.Event | Synchronized) -> int:
    """The worker's job on the stored draws, in turn, until ``stop`` is set; returns the number of jobs done."""
    th.set_num_threads(1)
    done = 0
    while not (stop.is_set() if isinstance(stop, threading.Event) else stop.value):
        search._bound_and_search(draws[done % len(draws)])
        done += 1
    return done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--init-model", default=None, help="a saved DCRL_DFG zip (a trained policy searches as in use)")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per round and setting")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    env, data = gym.make(args.env), load_dataset(args.dataset)
    dfg, search, draws = replayed_model(env, data, args.init_model, {}, 10_000, n_draws=20)
    td3 = td3_model(env, data)

    def loop_ms() -> float:
        return 1e3 * train_steps(dfg, args.steps) / args.steps

    start = time.perf_counter()
    for draw in draws:
        search._bound_and_search(draw)
    result: dict[str, object] = {"job_ms_alone": 1e3 * (time.perf_counter() - start) / len(draws)}
    times: dict[str, list[float]] = {"alone": [], "beside_thread": [], "beside_process": [], "td3": []}
    loop_ms()  # warm-up
    context = mp.get_context("fork")
    for _ in range(args.rounds):
        start = time.perf_counter()
        td3.train(gradient_steps=args.steps, batch_size=256)
        times["td3"].append(1e3 * (time.perf_counter() - start) / args.steps)
        times["alone"].append(loop_ms())
        event = threading.Event()
        thread = threading.Thread(target=run_jobs, args=(search, draws, event))
        thread.start()
        times["beside_thread"].append(loop_ms())
        event.set()
        thread.join()
        flag = context.Value("b", 0)
        process = context.Process(target=run_jobs, args=(search, draws, flag))
        process.start()
        time.sleep(1.0)  # the child starts its jobs
        times["beside_process"].append(loop_ms())
        flag.value = 1
        process.join()
    for name, values in times.items():
        result[f"{name}_ms"] = values
        result[f"{name}_median_ms"] = float(np.median(values))
    for name in ("beside_thread", "beside_process"):
        result[f"{name}_over_alone"] = [b / a for b, a in zip(times[name], times["alone"], strict=True)]
    result["command"] = "python scripts/worker_contention.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v
    )
    print(json.dumps(result, indent=1))
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
