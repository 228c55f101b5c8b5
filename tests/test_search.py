"""The exact searches against the definition (float64 distances to every point): the certified brute-force
scan and the KD-tree over keys in leaf order."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_dcrl.common.constraint import AUTO_BRUTE_FORCE_MIN_KEY_DIM, DatasetConstraint
from sb3_dcrl.common.search import BruteForceIndex, LeafOrderKDTree, leaf_order
from sb3_dcrl.datasets import OfflineDataset


def reference(data: np.ndarray, queries: np.ndarray) -> np.ndarray:
    return np.sqrt(((queries[:, None, :].astype(np.float64) - data[None].astype(np.float64)) ** 2).sum(-1))


@pytest.mark.parametrize("dim", [3, 59, 113])
@pytest.mark.parametrize("k", [1, 2, 5])
def test_knn_matches_the_definition(dim: int, k: int) -> None:
    rng = np.random.default_rng(dim + k)
    # Trajectory-like data (consecutive points close) with duplicates, scaled like keys.
    data = np.cumsum(rng.normal(0, 0.3, (3000, dim)), axis=0).astype(np.float32)
    data[-100:] = data[rng.integers(0, 2900, 100)]
    queries = (data[rng.integers(0, 3000, 200)] + rng.normal(0, 0.5, (200, dim))).astype(np.float32)
    index = BruteForceIndex(data, chunk_size=700)  # several chunks, one of them short
    dist, idx = index.query(queries, k=k)
    all_dist = reference(data, queries)
    expected = np.sort(all_dist, axis=1)[:, :k]
    got_dist = dist.reshape(200, k)
    np.testing.assert_allclose(got_dist, expected, rtol=1e-5, atol=1e-5)
    # The indices are at those distances (ties between duplicates allowed).
    np.testing.assert_allclose(np.take_along_axis(all_dist, idx.reshape(200, k), axis=1), expected, rtol=1e-5, atol=1e-5)
    assert dist.shape == ((200,) if k == 1 else (200, k))


def test_near_ties_are_rescanned_and_stay_exact() -> None:
    """Points all at about the same distance: the matrix-product bounds cannot tell them apart, so the
    answer has no certificate and the query is scanned again from the differences."""
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(5000, 40))
    radii = 30.0 + rng.uniform(0, 1e-5, 5000)
    data = (directions / np.linalg.norm(directions, axis=1, keepdims=True) * radii[:, None]).astype(np.float32)
    queries = np.zeros((4, 40), dtype=np.float32)
    index = BruteForceIndex(data, extra_candidates=0)
    dist, idx = index.query(queries, k=1)
    assert index.rescanned_count > 0
    all_dist = reference(data, queries)
    np.testing.assert_allclose(dist, all_dist.min(1), rtol=1e-6)
    np.testing.assert_allclose(all_dist[np.arange(4), idx], all_dist.min(1), rtol=1e-6)


def test_upper_bound_reports_missing_neighbours_like_pykdtree() -> None:
    data = np.array([[0.0, 0.0], [3.0, 0.0]], dtype=np.float32)
    index = BruteForceIndex(data)
    dist, idx = index.query(np.array([[1.0, 0.0], [2.5, 0.0], [10.0, 0.0]], dtype=np.float32), distance_upper_bound=1.5)
    np.testing.assert_allclose(dist[:2], [1.0, 0.5])
    assert np.isinf(dist[2]) and idx[2] == len(data)
    np.testing.assert_array_equal(idx[:2], [0, 1])
    with pytest.raises(ValueError, match="k must be"):
        index.query(data, k=3)
    with pytest.raises(ValueError, match="non-empty"):
        BruteForceIndex(np.zeros((0, 2), dtype=np.float32))


def test_auto_search_follows_the_key_dimension() -> None:
    rng = np.random.default_rng(0)

    def dataset(obs_dim: int) -> OfflineDataset:
        obs = rng.normal(size=(200, obs_dim)).astype(np.float32)
        act = rng.uniform(-1, 1, (200, 2)).astype(np.float32)
        return OfflineDataset(obs, act, np.zeros(200), obs, np.zeros(200, bool), np.zeros(200, bool))

    assert DatasetConstraint(dataset(AUTO_BRUTE_FORCE_MIN_KEY_DIM - 2)).search == "kdtree"
    assert DatasetConstraint(dataset(AUTO_BRUTE_FORCE_MIN_KEY_DIM - 1)).search == "brute"
    assert DatasetConstraint(dataset(AUTO_BRUTE_FORCE_MIN_KEY_DIM - 1), search="kdtree").search == "kdtree"
    with pytest.raises(ValueError, match="search must be"):
        DatasetConstraint(dataset(3), search="faiss")  # type: ignore[arg-type]


def test_auto_candidate_lists_with_the_full_scan_and_their_exactness(monkeypatch) -> None:
    """High-dimensional states get candidate lists when the search is the full scan and the dataset is
    small enough to afford its N^2 build; the lists' certificates keep the training path exact."""
    import torch as th

    from sb3_dcrl.common import constraint as constraint_module

    rng = np.random.default_rng(1)
    n, obs_dim = 9000, 45  # more than one chunk of the list build (4096 states)
    obs = np.cumsum(rng.normal(0, 0.1, (n, obs_dim)), axis=0).astype(np.float32)
    act = np.tanh(np.cumsum(rng.normal(0, 0.3, (n, 12)), axis=0)).astype(np.float32)
    data = OfflineDataset(obs, act, np.zeros(n), obs, np.zeros(n, bool), np.zeros(n, bool))
    constraint = DatasetConstraint(data, beta=0.5)
    assert constraint.search == "brute" and constraint.candidate_neighbours == 32
    assert DatasetConstraint(data, search="kdtree").candidate_neighbours == 0
    monkeypatch.setattr(constraint_module, "AUTO_CANDIDATE_MAX_BRUTE_BUILD", n - 1)
    assert DatasetConstraint(data).candidate_neighbours == 0

    idx = rng.integers(0, n, 128)
    for noise in (0.0, 0.1, 1.0):
        actions = np.clip(act[idx] + rng.normal(0, noise, (128, 12)), -1, 1).astype(np.float32)
        dist, _ = constraint.distance_at_indices(th.as_tensor(idx), th.as_tensor(actions))
        keys = constraint.keys(obs[idx], actions)
        expected = reference(constraint.dataset_keys, keys).min(1)
        np.testing.assert_allclose(dist.numpy(), expected, rtol=1e-5, atol=1e-5)
    assert constraint.certified_count > 0


def test_a_lower_matmul_precision_widens_the_certificate_and_stays_exact() -> None:
    """Under TF32 or bfloat16 products (set_float32_matmul_precision) the error bound grows with the unit
    round-off: fewer answers are certified, the rescans keep every answer exact."""
    from sb3_dcrl.common.search import matmul_unit_roundoff

    rng = np.random.default_rng(3)
    data = np.cumsum(rng.normal(0, 0.3, (4000, 23)), axis=0).astype(np.float32)
    queries = (data[rng.integers(0, 4000, 300)] + rng.normal(0, 0.3, (300, 23))).astype(np.float32)
    expected = reference(data, queries).min(axis=1)
    previous = th.get_float32_matmul_precision()
    rescans = {}
    try:
        for precision, unit in (("highest", 2.0**-24), ("high", 2.0**-11), ("medium", 2.0**-8)):
            th.set_float32_matmul_precision(precision)
            assert matmul_unit_roundoff(th.device("cpu")) == unit
            index = BruteForceIndex(data, extra_candidates=2)
            dist, _ = index.query(queries)
            np.testing.assert_allclose(dist, expected, rtol=1e-5, atol=1e-5)
            rescans[precision] = index.rescanned_count
    finally:
        th.set_float32_matmul_precision(previous)
    assert rescans["highest"] <= rescans["high"] <= rescans["medium"] and rescans["medium"] > rescans["highest"]


def test_the_torch_search_gives_the_kdtree_answers() -> None:
    """search="torch" (the full scan on a device; the CPU here) against pykdtree, with its candidate lists."""
    rng = np.random.default_rng(4)
    obs = np.cumsum(rng.normal(0, 0.2, (3000, 11)), axis=0).astype(np.float32)
    data = OfflineDataset(
        obs,
        rng.uniform(-1, 1, (3000, 3)).astype(np.float32),
        np.zeros(3000, np.float32),
        np.roll(obs, -1, 0),
        np.zeros(3000, np.float32),
        np.zeros(3000, np.float32),
    )
    kdtree, torch_search = DatasetConstraint(data, search="kdtree"), DatasetConstraint(data, search="torch")
    assert torch_search.search == "torch" and isinstance(torch_search.tree, BruteForceIndex)
    assert torch_search.search_device == th.device("cpu")
    np.testing.assert_array_equal(torch_search.neighbour_radius, kdtree.neighbour_radius)
    queries = (obs[rng.integers(0, 3000, 500)] + rng.normal(0, 0.3, (500, 11))).astype(np.float32)
    actions = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    np.testing.assert_allclose(
        torch_search.distance(queries, actions), kdtree.distance(queries, actions), rtol=1e-5, atol=1e-6
    )
    assert torch_search.epsilon == pytest.approx(kdtree.epsilon, rel=1e-5)


def test_leaf_order_is_a_permutation_that_sorts_a_line() -> None:
    rng = np.random.default_rng(0)
    line = rng.normal(size=(1000, 1)).astype(np.float32)
    order = leaf_order(line, leaf_size=1)
    # Halving at the median down to single points lists a line left to right.
    np.testing.assert_array_equal(line[order, 0], np.sort(line[:, 0]))
    points = rng.normal(size=(999, 5)).astype(np.float32)
    for leaf_size in (1, 8, 2000):
        np.testing.assert_array_equal(np.sort(leaf_order(points, leaf_size)), np.arange(999))
    # Cells of 8: each lies on its side of the first split, along the widest coordinate.
    order = leaf_order(points, leaf_size=8)
    widest = int(np.argmax(np.ptp(points, axis=0)))
    assert points[order[:499], widest].max() <= points[order[499:], widest].min()
    with pytest.raises(ValueError, match="leaf_size"):
        leaf_order(points, leaf_size=0)


@pytest.mark.parametrize("k", [1, 3])
def test_the_leaf_order_tree_answers_in_the_data_indices(k: int) -> None:
    rng = np.random.default_rng(k)
    data = np.cumsum(rng.normal(0, 0.3, (3000, 6)), axis=0).astype(np.float32)
    queries = (data[rng.integers(0, 3000, 200)] + rng.normal(0, 0.5, (200, 6))).astype(np.float32)
    tree = LeafOrderKDTree(data, leafsize=4)
    assert not np.array_equal(tree.order, np.arange(3000))  # the layout did change
    np.testing.assert_array_equal(tree.rank[tree.order], np.arange(3000))
    dist, idx = tree.query(queries, k=k)
    all_dist = reference(data, queries)
    expected = np.sort(all_dist, axis=1)[:, :k]
    np.testing.assert_allclose(dist.reshape(200, k), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.take_along_axis(all_dist, idx.reshape(200, k), axis=1), expected, rtol=1e-5, atol=1e-5)
    # Beyond the bound: distance inf and index N, as pykdtree answers.
    bound = float(np.median(expected[:, 0]))
    dist, idx = tree.query(queries, k=1, distance_upper_bound=bound)
    far = expected[:, 0] > bound * (1 + 1e-5)
    assert far.any() and (~far).any()
    assert np.all(np.isinf(dist[far])) and np.all(idx[far] == 3000)
    np.testing.assert_allclose(all_dist[~far, idx[~far]], expected[~far, 0], rtol=1e-5)


@pytest.mark.parametrize("index", [BruteForceIndex, LeafOrderKDTree])
@pytest.mark.parametrize("shape", [(0, 3), (5,)])
def test_both_indices_refuse_empty_or_flat_data(index: type, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"non-empty \(N, D\) array"):
        index(np.zeros(shape, dtype=np.float32))
