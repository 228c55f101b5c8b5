"""How much two compute threads of one process slow each other on this machine.

Jobs like a DCRL_DFG step's parts, one torch thread: batched 256-wide matmuls (the critic ensemble), pykdtree
queries on 1M x 23 random keys (the search), and many tiny torch ops (Python-bound, the GIL held between kernels).
Each pair is timed alone, one after the other, then both at once in two threads; a ratio of the time together to
the longer job alone near 1 means the two overlap fully, 2 that they run as if one after the other.

    python scripts/thread_contention.py

Measured (docs/benchmarks.md, *The next batch drawn in the worker*).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import torch as th
from pykdtree.kdtree import KDTree

th.set_num_threads(1)
rng = np.random.default_rng(0)
keys = rng.standard_normal((1_000_000, 23)).astype(np.float32)
tree = KDTree(keys, leafsize=8)
queries = (keys[rng.integers(0, len(keys), 512)] + 0.02 * rng.standard_normal((512, 23))).astype(np.float32)
weights, inputs = th.randn(4, 256, 256), th.randn(4, 256, 256)


def matmuls(n: int = 400) -> None:
    for _ in range(n):
        th.bmm(th.relu(th.bmm(inputs, weights)), weights)


def tree_queries(n: int = 10) -> None:
    for _ in range(n):
        tree.query(queries, k=1)


def tiny_ops(n: int = 4000) -> None:
    values = th.randn(256, 8)
    for _ in range(n):
        values = (values * 1.0001 + 0.0001).clamp_(-5, 5)


def timed(*jobs: Callable[[], None]) -> float:
    threads = [threading.Thread(target=job) for job in jobs]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return time.perf_counter() - start


if __name__ == "__main__":
    pairs = [
        (tree_queries, tree_queries),
        (matmuls, matmuls),
        (matmuls, tree_queries),
        (tiny_ops, tree_queries),
        (tiny_ops, tiny_ops),
        (matmuls, tiny_ops),
    ]
    for first, second in pairs:
        alone = max(timed(first), timed(second))
        together = timed(first, second)
        pair = f"{first.__name__} + {second.__name__}"
        print(f"{pair}: longer alone {alone:.3f} s, together {together:.3f} s (x{together / alone:.2f})")
