"""Exactness of the dataset constraint against brute force, and the costs it owns (docs/design.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_dcrl.common.constraint import DatasetConstraint
from sb3_dcrl.datasets import OfflineDataset


def trajectory_dataset(n: int = 3000, obs_dim: int = 5, action_dim: int = 2, duplicates: int = 200, seed: int = 0):
    """Random-walk trajectories (consecutive states close, as in real data) with duplicated pairs."""
    rng = np.random.default_rng(seed)
    obs = np.cumsum(rng.normal(0, 0.1, (n, obs_dim)), axis=0).astype(np.float32)
    actions = np.tanh(np.cumsum(rng.normal(0, 0.3, (n, action_dim)), axis=0)).astype(np.float32)
    dup = rng.integers(0, n, duplicates)
    obs[-duplicates:], actions[-duplicates:] = obs[dup], actions[dup]
    timeouts = np.zeros(n, dtype=bool)
    timeouts[99::100] = True
    return OfflineDataset(obs, actions, np.zeros(n), np.roll(obs, -1, axis=0), np.zeros(n, dtype=bool), timeouts)


def brute_force(constraint: DatasetConstraint, data: OfflineDataset, obs: np.ndarray, actions: np.ndarray):
    """Float64 distances to every dataset key, recomputed from the definition."""
    mean = data.observations.astype(np.float64).mean(0)
    std = np.maximum(data.observations.astype(np.float64).std(0), 1e-3)
    scaled = constraint.scale_actions(data.actions).astype(np.float64)
    keys = np.concatenate([constraint.beta * (data.observations - mean) / std, scaled], axis=1)
    query = np.concatenate([constraint.beta * (obs - mean) / std, constraint.scale_actions(actions)], axis=1)
    dist = np.sqrt(((query[:, None, :] - keys[None, :, :]) ** 2).sum(-1))
    return dist.min(1), dist


@pytest.mark.parametrize("search", ["kdtree", "brute", "torch"])
@pytest.mark.parametrize("beta", [0.5, 2.0, 5.0])
def test_distance_matches_brute_force(beta: float, search: str) -> None:
    data = trajectory_dataset()
    constraint = DatasetConstraint(data, beta=beta, search=search)  # type: ignore[arg-type]
    rng = np.random.default_rng(1)
    idx = rng.integers(0, len(data), 300)
    obs = data.observations[idx] + rng.normal(0, 0.05, (300, data.obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (300, data.action_dim)).astype(np.float32)
    expected, all_dist = brute_force(constraint, data, obs, actions)
    np.testing.assert_allclose(constraint.distance(obs, actions), expected, rtol=1e-5, atol=1e-5)
    # The nearest action belongs to a key at the minimal distance (ties from duplicates allowed).
    _, nearest_idx = constraint.query(obs, actions)
    np.testing.assert_allclose(all_dist[np.arange(300), nearest_idx], expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(constraint.nearest_actions(obs, actions), data.actions[nearest_idx])


def test_dataset_pairs_have_zero_distance_and_cost_minus_epsilon() -> None:
    data = trajectory_dataset()
    constraint = DatasetConstraint(data, epsilon=0.2)
    d = constraint.distance(data.observations[:500], data.actions[:500])
    np.testing.assert_array_equal(d, 0.0)
    np.testing.assert_allclose(constraint.cost(data.observations[:500], data.actions[:500]), -0.2)
    np.testing.assert_array_equal(constraint.cost(data.observations[:500], data.actions[:500], kind="binary"), 0.0)


@pytest.mark.parametrize("kind", ["value", "binary"])
def test_cost_signs_and_forms(kind: str) -> None:
    data = trajectory_dataset()
    constraint = DatasetConstraint(data, epsilon=0.1, d_max=1.5)
    rng = np.random.default_rng(2)
    obs = data.observations[:400]
    actions = np.clip(data.actions[:400] + rng.normal(0, 0.3, (400, 2)), -1, 1).astype(np.float32)
    d, _ = brute_force(constraint, data, obs, actions)
    h = constraint.cost(obs, actions, kind=kind)  # type: ignore[arg-type]
    if kind == "value":
        np.testing.assert_allclose(h, np.minimum(d, 1.5) - 0.1, rtol=1e-5, atol=1e-5)
    else:
        np.testing.assert_array_equal(h, (d > 0.1).astype(np.float32))
    # h > 0 is a violation: exactly the pairs farther than epsilon.
    far = d > 0.1 + 1e-4
    near = d < 0.1 - 1e-4
    assert np.all(h[far] > 0) and np.all(h[near] <= 0)
    assert far.any() and near.any()


@pytest.mark.parametrize("noise", [0.0, 0.05, 0.5, 2.0])
@pytest.mark.parametrize(
    ("neighbours", "window", "search"),
    [
        *[(0, 0, "kdtree"), (0, 2, "kdtree"), (1, 0, "kdtree"), (8, 0, "kdtree"), (64, 0, "kdtree")],
        *[(0, 2, "brute"), (8, 0, "brute"), (8, 0, "torch")],
    ],
)
def test_distance_at_indices_is_exact(noise: float, neighbours: int, window: int, search: str) -> None:
    """The bound-pruned training path equals brute force, for actions near and far from the data,
    with trajectory windows and with candidate lists of several sizes, with either search."""
    data = trajectory_dataset(duplicates=300)
    constraint = DatasetConstraint(
        data,
        beta=2.0,
        candidate_neighbours=neighbours,
        neighbour_window=window,
        search=search,  # type: ignore[arg-type]
    )
    rng = np.random.default_rng(3)
    idx = rng.integers(0, len(data), 256)
    actions = np.clip(data.actions[idx] + rng.normal(0, noise, (256, 2)), -1, 1).astype(np.float32)
    dist, nearest = constraint.distance_at_indices(th.as_tensor(idx), th.as_tensor(actions))
    expected, all_dist = brute_force(constraint, data, data.observations[idx], actions)
    np.testing.assert_allclose(dist.numpy(), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(all_dist[np.arange(256), nearest.numpy()], expected, rtol=1e-5, atol=1e-5)


def test_action_space_rescaling() -> None:
    """Keys use actions in [-1, 1]: a dataset in [-2, 2] units is rescaled consistently."""
    base = trajectory_dataset()
    data = OfflineDataset(
        base.observations, base.actions * 2.0, base.rewards, base.next_observations, base.terminals, base.timeouts
    )
    space = spaces.Box(-2.0, 2.0, (2,), np.float32)
    scaled = DatasetConstraint(data, action_space=space, epsilon=0.1)
    unscaled = DatasetConstraint(base, epsilon=0.1)
    obs, actions = base.observations[:50], base.actions[:50] + 0.2
    np.testing.assert_allclose(scaled.distance(obs, actions * 2.0), unscaled.distance(obs, actions), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        scaled.nearest_actions(obs, actions * 2.0), 2.0 * unscaled.nearest_actions(obs, actions), atol=1e-6
    )


@pytest.mark.parametrize("search", ["kdtree", "brute", "torch"])
def test_epsilon_calibration_is_leave_one_out_percentile(search: str) -> None:
    data = trajectory_dataset(n=800, duplicates=50)
    constraint = DatasetConstraint(data, epsilon_percentile=75.0, search=search)  # type: ignore[arg-type]
    _, all_dist = brute_force(constraint, data, data.observations, data.actions)
    np.fill_diagonal(all_dist, np.inf)  # leave one out: a duplicate elsewhere still counts at 0
    expected = np.percentile(all_dist.min(1), 75.0)
    assert constraint.epsilon == pytest.approx(expected, rel=1e-4, abs=1e-6)


def test_bad_input_is_refused() -> None:
    data = trajectory_dataset(n=300, duplicates=10)
    with pytest.raises(ValueError, match="beta"):
        DatasetConstraint(data, beta=0.0)
    constraint = DatasetConstraint(data)
    with pytest.raises(ValueError, match="obs have dimension"):
        constraint.distance(np.zeros((3, 4)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="Length mismatch"):
        constraint.distance(np.zeros((3, 5)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        constraint.distance(np.full((1, 5), np.nan), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="cost kind"):
        constraint.cost(np.zeros((1, 5)), np.zeros((1, 2)), kind="hinge")  # type: ignore[arg-type]


def test_candidate_lists_are_the_nearest_states_and_certify_near_data_queries() -> None:
    """The lists hold the K nearest dataset states by state (brute force); dataset pairs are certified."""
    data = trajectory_dataset(n=1500, duplicates=1)
    constraint = DatasetConstraint(data, candidate_neighbours=16)
    assert constraint.neighbour_index is not None and constraint.neighbour_radius is not None
    states = constraint.dataset_keys[:, : data.obs_dim].astype(np.float64)
    state_dist = np.sqrt(((states[:, None, :] - states[None, :, :]) ** 2).sum(-1))
    kth = np.sort(state_dist, axis=1)[:, 15]
    np.testing.assert_allclose(constraint.neighbour_radius, kth, rtol=1e-5, atol=1e-6)
    listed = np.take_along_axis(state_dist, constraint.neighbour_index.astype(np.int64), axis=1)
    assert np.all(listed <= kth[:, None] * (1 + 1e-5) + 1e-6)
    # A dataset pair is its own candidate at distance 0: always certified, no tree search.
    query = constraint.candidate_bounds(th.arange(100), th.as_tensor(constraint.scaled_actions[:100]))
    assert np.all(query.certified) and np.all(query.bound == 0.0)
    before = constraint.tree_improved_count
    constraint.refine(*query)
    assert constraint.certified_count == 100 and constraint.tree_improved_count == before
    with pytest.raises(ValueError, match="candidate_neighbours"):
        DatasetConstraint(data, candidate_neighbours=-1)


def test_candidate_lists_longer_than_the_dataset_certify_every_query() -> None:
    data = trajectory_dataset(n=200, duplicates=10)
    constraint = DatasetConstraint(data, candidate_neighbours=500)
    assert constraint.candidate_neighbours == 200
    rng = np.random.default_rng(5)
    idx = rng.integers(0, 200, 64)
    actions = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    query = constraint.candidate_bounds(th.as_tensor(idx), th.as_tensor(actions))
    assert np.all(query.certified)
    expected = brute_force(constraint, data, data.observations[idx], actions)[0]
    np.testing.assert_allclose(query.bound, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("neighbours", [0, 4, 32])
def test_candidate_bounds_at_off_dataset_states_are_exact(neighbours: int) -> None:
    """Model states near a dataset state: candidates around it bound the search, the certificate
    shrinks by the state offset (triangle inequality), and the result is exact."""
    data = trajectory_dataset()
    constraint = DatasetConstraint(data, candidate_neighbours=neighbours)
    rng = np.random.default_rng(4)
    idx = rng.integers(0, len(data), 200)
    obs = (data.observations[idx] + rng.normal(0, 0.05, (200, data.obs_dim))).astype(np.float32)
    actions = np.clip(data.actions[idx] + rng.normal(0, 0.1, (200, 2)), -1, 1).astype(np.float32)
    dist, nearest = constraint.refine(
        *constraint.candidate_bounds(th.as_tensor(idx), th.as_tensor(actions), obs=th.as_tensor(obs))
    )
    expected, all_dist = brute_force(constraint, data, obs, actions)
    np.testing.assert_allclose(dist, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(all_dist[np.arange(200), nearest], expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("search", ["kdtree", "brute", "torch"])
def test_refine_with_a_clip_is_exact_below_it_and_reports_the_clip_above(search: str) -> None:
    """refine(clip=c) gives min(d, c) exactly: near pairs keep their distance and nearest key, far ones get c."""
    data = trajectory_dataset()
    constraint = DatasetConstraint(data, candidate_neighbours=8, search=search)
    rng = np.random.default_rng(6)
    idx = rng.integers(0, len(data), 300)
    # Shifts from none to far off the data, so that both sides of the clip are exercised.
    shift = rng.normal(0, 1, (300, data.obs_dim)) * np.repeat([0.0, 0.05, 0.5, 3.0], 75)[:, None]
    obs = (data.observations[idx] + shift * data.observations.std(0)).astype(np.float32)
    actions = rng.uniform(-1, 1, (300, 2)).astype(np.float32)
    query = constraint.candidate_bounds(th.as_tensor(idx), th.as_tensor(actions), obs=th.as_tensor(obs))
    clip = constraint.d_max
    dist, nearest = constraint.refine(*query, clip=clip)
    expected, all_dist = brute_force(constraint, data, obs, actions)
    assert (expected > clip).sum() > 20 and (expected < clip).sum() > 20
    np.testing.assert_allclose(dist, np.minimum(expected, clip), rtol=1e-5, atol=1e-5)
    near = expected < clip * (1 - 1e-4)
    np.testing.assert_allclose(all_dist[np.arange(300), nearest][near], expected[near], rtol=1e-5, atol=1e-5)
    cost = constraint.cost_from_distance
    np.testing.assert_allclose(cost(dist), cost(expected.astype(np.float32)), atol=1e-5)


def test_default_d_max_exceeds_epsilon_and_a_vacuous_clip_is_refused() -> None:
    data = trajectory_dataset(n=500, duplicates=10)
    constraint = DatasetConstraint(data, epsilon=10.0)
    assert constraint.d_max == pytest.approx(10.0 + 2.0 * np.sqrt(2))
    far = constraint.cost(data.observations[:5] + 100.0, data.actions[:5])
    assert np.all(far > 0)  # a large epsilon no longer makes h > 0 impossible
    with pytest.raises(ValueError, match="must exceed epsilon"):
        DatasetConstraint(data, epsilon=3.0, d_max=2.0)


def test_the_constraint_owns_the_cost_form_and_a_second_tolerance() -> None:
    """cost_from_distance(d) uses the constraint's epsilon, d_max and cost kind; epsilon2 widens the clip."""
    data = trajectory_dataset(n=500, duplicates=10)
    d = th.tensor([0.0, 0.15, 0.3, 50.0])
    binary = DatasetConstraint(data, epsilon=0.2, cost_kind="binary")
    th.testing.assert_close(binary.cost_from_distance(d), th.tensor([0.0, 0.0, 1.0, 1.0]))
    np.testing.assert_array_equal(binary.cost(data.observations[:5], data.actions[:5]), 0.0)  # pairs: d = 0
    two = DatasetConstraint(data, epsilon=0.2, epsilon2_scale=3.0)
    assert two.epsilons == (0.2, pytest.approx(0.6)) and two.epsilon2 == pytest.approx(0.6)
    assert two.d_max == pytest.approx(0.6 + 2.0 * np.sqrt(2))  # relative to the wide tolerance
    th.testing.assert_close(two.cost_from_distance(d, two.epsilon2), th.clamp(d, max=two.d_max) - two.epsilon2)
    assert DatasetConstraint(data, epsilon=0.2, epsilon2=0.5, epsilon2_scale=3.0).epsilon2 == 0.5  # explicit wins
    assert DatasetConstraint(data, epsilon=0.2).epsilons == (0.2,)
    with pytest.raises(ValueError, match="epsilon1 must be < epsilon2"):
        DatasetConstraint(data, epsilon=0.2, epsilon2=0.1)
    with pytest.raises(ValueError, match="must exceed epsilon2"):
        DatasetConstraint(data, epsilon=0.2, epsilon2=0.5, d_max=0.4)
    with pytest.raises(ValueError, match="cost_kind must be 'value' or 'binary'"):
        DatasetConstraint(data, epsilon=0.2, cost_kind="hinge")  # type: ignore[arg-type]
