"""Exact nearest-neighbour searches with pykdtree's interface: a KD-tree over keys stored in leaf order, and a
brute-force scan for keys of many dimensions.

:class:`LeafOrderKDTree` is pykdtree's KD-tree over a copy of the keys permuted so that the points of a leaf,
and of neighbouring leaves, lie next to each other in memory (:func:`leaf_order`): the tree reads its leaves'
points through an index, and in the dataset's own order those reads land all over a large array. The answers
are the same; on the 1M walker2d and hopper files a training step's searches took a third and a fifth less time
(docs/benchmarks.md).

A KD-tree prunes well in the 14-23 dimensions of the locomotion keys, but for the 59 of Go1's
(47 state + 12 action) its search visits most of the tree: measured on a Go1 dataset, 3.5 s for 256
queries, against 0.54 s for a plain ``torch.cdist`` over all keys. :class:`BruteForceIndex` scans
every key with matrix products (BLAS speed) and stays **exact**:

- the squared distances ``|q|^2 + |x|^2 - 2 q.x`` from a float32 matrix product carry a rounding
  error, bounded per pair by ``err = c * (|q|^2 + |x|^2)`` with ``c = 2 (D + 4) u`` (D the key
  dimension, ``u = 2^-24`` the float32 unit round-off, larger where torch lets products run in TF32 or
  bfloat16, :func:`matmul_unit_roundoff`; the usual bound of a D-term dot product, doubled);
- per query the ``k + extra`` keys of smallest ``|x|^2 - 2 q.x`` are kept and their distances
  recomputed from the differences ``q - x`` (the reference computation);
- the answer is **certified** when its k-th distance squared is at most the smallest approximate
  squared distance of the keys left out less the largest error: none of them can be closer. The few
  queries without a certificate are scanned again from the differences, chunk by chunk, which is the
  definition of the nearest key.

With ``device`` the keys stay on that device (e.g. the training GPU, ``search="torch"`` of
:class:`~sb3_dcrl.common.constraint.DatasetConstraint`) and every product runs there; queries and answers
cross as numpy arrays, a few kilobytes per training batch.
"""

from __future__ import annotations

import numpy as np
import torch as th

#: float32 unit round-off
_UNIT_ROUNDOFF = 2.0**-24


def matmul_unit_roundoff(device: th.device) -> float:
    """Unit round-off of float32 matrix products on ``device`` under torch's current precision settings.

    ``torch.set_float32_matmul_precision("high")`` (or ``allow_tf32`` on CUDA) lets products run in TF32,
    with a 10-bit mantissa, and ``"medium"`` in bfloat16: the certificate must then allow for their larger
    error, or it could certify a wrong neighbour.
    """
    precision = th.get_float32_matmul_precision()
    if precision == "medium":
        return 2.0**-8
    if precision == "high" or (device.type == "cuda" and th.backends.cuda.matmul.allow_tf32):
        return 2.0**-11
    return _UNIT_ROUNDOFF


def _as_points(data: np.ndarray) -> np.ndarray:
    """``data`` as a contiguous float32 ``(N, D)`` array (a view when it already is one); raises when empty or not 2-d."""
    points = np.ascontiguousarray(data, dtype=np.float32)
    if points.ndim != 2 or len(points) == 0:
        raise ValueError(f"data must be a non-empty (N, D) array, got shape {points.shape}.")
    return points


def leaf_order(points: np.ndarray, leaf_size: int = 8) -> np.ndarray:
    """A permutation of ``points`` (``(N, D)``) that keeps the cells of a KD partition contiguous.

    Cells are split in halves at the median of their widest coordinate until they hold at most ``leaf_size``
    points; the permutation lists the cells left to right. The order of the points inside a cell is left as it is.

    :param points: the points to order
    :param leaf_size: cells of at most this many points are not split further
    :return: ``(N,)`` int64 indices into ``points``
    """
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size}.")
    order = np.arange(len(points))
    cells = [(0, len(points))]
    while cells:
        lo, hi = cells.pop()
        if hi - lo <= leaf_size:
            continue
        members = order[lo:hi]
        cell = points[members]
        widest = int(np.argmax(cell.max(axis=0) - cell.min(axis=0)))
        half = (hi - lo) // 2
        order[lo:hi] = members[np.argpartition(cell[:, widest], half)]
        cells += [(lo, lo + half), (lo + half, hi)]
    return order


class LeafOrderKDTree:
    """pykdtree's ``KDTree`` over ``data`` stored in :func:`leaf_order`, answering in ``data``'s indices.

    Same call as ``KDTree.query``; a neighbour farther than ``distance_upper_bound`` comes back as distance ``inf``
    and index ``N``, as there. The tree holds a permuted copy of ``data`` (``N * D`` float32 more memory).

    :param data: the points to search, ``(N, D)``
    :param leafsize: leaf size of the KD-tree
    :param order_leaf_size: cell size of the permutation (:func:`leaf_order`)
    """

    def __init__(self, data: np.ndarray, leafsize: int = 16, order_leaf_size: int = 8) -> None:
        from pykdtree.kdtree import KDTree

        data = _as_points(data)
        self.n, self.dim = data.shape
        #: ``order[j]`` is the index in ``data`` of the tree's ``j``-th point
        self.order = leaf_order(data, order_leaf_size)
        #: ``rank[i]`` is the tree position of ``data[i]``: queries sorted by it read nearby memory one after another
        self.rank = np.empty(self.n, dtype=np.int64)
        self.rank[self.order] = np.arange(self.n)
        self._tree = KDTree(np.ascontiguousarray(data[self.order]), leafsize=leafsize)

    def query(
        self, query_pts: np.ndarray, k: int = 1, distance_upper_bound: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact ``k`` nearest data points of each query: ``(distances, indices into data)``."""
        dist, index = self._tree.query(query_pts, k=k, distance_upper_bound=distance_upper_bound)
        found = index < self.n
        index = index.astype(np.int64)  # pykdtree answers uint32 for small trees
        index[found] = self.order[index[found]]
        return dist, index


class BruteForceIndex:
    """Exact k-nearest neighbours of query points among ``data`` (``(N, D)`` float32) by a full scan.

    Same call as pykdtree's ``KDTree.query``: distances and indices, ``(m,)`` for ``k = 1`` and
    ``(m, k)`` otherwise; with ``distance_upper_bound`` a neighbour farther than the bound is
    reported as distance ``inf`` and index ``N``.

    :param data: the points to search, ``(N, D)``; kept as a view when already float32 and contiguous
    :param chunk_size: data points per matrix product
    :param query_block: queries per matrix product (memory: ``query_block * chunk_size`` floats, 64 MiB by default)
    :param extra_candidates: candidates kept beyond ``k`` per query before certification
    :param device: where the keys live and the products run (default the CPU, sharing ``data``'s memory)
    """

    def __init__(
        self,
        data: np.ndarray,
        chunk_size: int = 16_384,
        query_block: int = 1024,
        extra_candidates: int = 8,
        device: th.device | str = "cpu",
    ) -> None:
        data = _as_points(data)
        self.n, self.dim = data.shape
        self.chunk_size = int(chunk_size)
        self.query_block = int(query_block)
        self.extra_candidates = int(extra_candidates)
        self.device = th.device(device)
        self._data_t = th.from_numpy(data).to(self.device)
        self._sq_norms = (self._data_t.double() ** 2).sum(dim=1).float()
        self._max_sq_norm = float(self._sq_norms.max())
        #: queries whose fast answer had no certificate and were scanned again (a counter)
        self.rescanned_count = 0

    def query(
        self, query_pts: np.ndarray, k: int = 1, distance_upper_bound: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact ``k`` nearest data points of each query: ``(distances, indices)`` (see the class)."""
        queries = th.from_numpy(np.ascontiguousarray(query_pts, dtype=np.float32).reshape(-1, self.dim)).to(self.device)
        if not 1 <= k <= self.n:
            raise ValueError(f"k must be in [1, {self.n}], got {k}.")
        with th.no_grad():
            # Blocks of queries bound the memory of the distance matrices (query_block x chunk_size floats).
            parts = [self._certified_knn(block, k) for block in th.split(queries, self.query_block)]
            sq_dist, index = th.cat([p[0] for p in parts]), th.cat([p[1] for p in parts])
        dist = sq_dist.sqrt().cpu().numpy().astype(np.float32)
        idx = index.cpu().numpy().astype(np.int64)
        if distance_upper_bound is not None:
            outside = dist > distance_upper_bound
            dist[outside] = np.inf
            idx[outside] = self.n
        return (dist[:, 0], idx[:, 0]) if k == 1 else (dist, idx)

    def _certified_knn(self, queries: th.Tensor, k: int) -> tuple[th.Tensor, th.Tensor]:
        m = len(queries)
        keep = min(self.n, k + self.extra_candidates)
        q_sq = (queries.double() ** 2).sum(dim=1).float()
        # Ranking by |x|^2 - 2 q.x (|q|^2 is the same for a whole row): one matrix product per chunk.
        best_rank = th.full((m, keep), np.inf, device=self.device)
        best_index = th.zeros((m, keep), dtype=th.long, device=self.device)
        for lo in range(0, self.n, self.chunk_size):
            chunk = self._data_t[lo : lo + self.chunk_size]
            rank = th.addmm(self._sq_norms[None, lo : lo + self.chunk_size], queries, chunk.T, alpha=-2.0)
            values, where = th.topk(rank, min(keep, len(chunk)), dim=1, largest=False)
            best_rank, best_index = _keep_smallest(best_rank, best_index, values, where + lo, keep)
        # Distances of the candidates from the differences, the reference computation.
        exact = ((self._data_t[best_index] - queries[:, None, :]) ** 2).sum(dim=2)
        exact_sorted, order = exact.sort(dim=1)
        index_sorted = best_index.gather(1, order)
        sq_dist, index = exact_sorted[:, :k].clone(), index_sorted[:, :k].clone()
        if keep < self.n:
            # A key left out ranks at least the last kept one; its squared distance is at least that
            # rank plus |q|^2, less the rounding error of the product, bounded with the largest |x|^2.
            # Read at each call: the precision setting may change after the index is built.
            error = 2.0 * (self.dim + 4) * matmul_unit_roundoff(self.device) * (q_sq + self._max_sq_norm)
            certified = sq_dist[:, -1] <= best_rank[:, -1] + q_sq - error
            rescan = th.nonzero(~certified)[:, 0]
            if len(rescan) > 0:
                self.rescanned_count += len(rescan)
                sq_dist[rescan], index[rescan] = self._full_scan(queries[rescan], k)
        return sq_dist, index

    def _full_scan(self, queries: th.Tensor, k: int) -> tuple[th.Tensor, th.Tensor]:
        """k nearest by the differences to every data point, in chunks (the definition; slow)."""
        best = th.full((len(queries), k), np.inf, device=self.device)
        best_index = th.zeros((len(queries), k), dtype=th.long, device=self.device)
        step = max(1, self.chunk_size // 16)
        for lo in range(0, self.n, step):
            chunk = self._data_t[lo : lo + step]
            sq = ((chunk[None, :, :] - queries[:, None, :]) ** 2).sum(dim=2)
            chunk_index = th.arange(lo, lo + len(chunk), device=self.device).expand(len(queries), -1)
            best, best_index = _keep_smallest(best, best_index, sq, chunk_index, k)
        return best, best_index


def _keep_smallest(
    values: th.Tensor, index: th.Tensor, new_values: th.Tensor, new_index: th.Tensor, keep: int
) -> tuple[th.Tensor, th.Tensor]:
    """The ``keep`` smallest values per row of two candidate sets, with their indices (a running top-k)."""
    merged_values = th.cat([values, new_values], dim=1)
    merged_index = th.cat([index, new_index], dim=1)
    kept, order = th.topk(merged_values, keep, dim=1, largest=False)
    return kept, merged_index.gather(1, order)
