"""The dataset constraint: keys, exact nearest-neighbour distance and the violation cost h (docs/design.md).

Key of a pair: ``k(s, a) = [beta * s_hat, a]`` with ``s_hat`` the state normalised by the dataset
mean and std (std floored at 1e-3) and ``a`` the action in SB3's ``[-1, 1]`` box. The
point-to-set distance ``d(s, a) = min_i ||k(s, a) - k_i||_2`` over the dataset keys is computed
**exactly** with a KD-tree (pykdtree), or for keys of many dimensions with a certified full scan by
matrix products (:mod:`sb3_dcrl.common.search`). The cost is ``h = min(d, d_max) - epsilon`` (value form)
or ``h = 1[d > epsilon]`` (binary form): ``h > 0`` is a violation (out of distribution). The constraint
owns ``epsilon`` (and DCRL-DFI's wider ``epsilon2``), ``d_max`` and the cost form:
:meth:`DatasetConstraint.cost_from_distance` turns distances into costs.

The training step queries pairs whose state is a dataset state ``s_i`` (the batch states and,
inside an episode, the next states). Once, at construction, each dataset state gets the list of its
``K`` nearest dataset states (by the state part of the key) and the state distance ``r_i`` of the
``K``-th. For a query ``(s_i, a)`` the keys of that list give an upper bound ``U`` that one of them
attains; every key outside the list is at least ``r_i`` away (its state part alone is), so when
``U <= r_i`` the bound **is** the exact distance (a certificate). Only the queries without one go to
the KD-tree, searching for keys closer than ``U``. The result is exact either way (see
:meth:`DatasetConstraint.distance_at_indices`).
"""

from __future__ import annotations

import os
import time
from typing import Any, Literal, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_dcrl.common.search import BruteForceIndex, LeafOrderKDTree
from sb3_dcrl.datasets.offline import OfflineDataset

CostKind = Literal["value", "binary"]

#: Floor of the state standard deviation used for normalisation.
STD_FLOOR = 1e-3
#: ``candidate_neighbours=None`` builds lists of this length ...
AUTO_CANDIDATES = 32
#: ... for states of at most this many dimensions (HalfCheetah and Walker2d have 17; Go1 47, Ant 105)
AUTO_CANDIDATE_MAX_STATE_DIM = 17
#: ... and, with the brute-force search, for datasets of at most this many pairs whatever their state
#: dimension (the K-NN build is then a full scan, ``N^2`` work)
AUTO_CANDIDATE_MAX_BRUTE_BUILD = 100_000
#: ``search="auto"`` scans all keys (:class:`~sb3_dcrl.common.search.BruteForceIndex`) for keys of more
#: than this many dimensions, and uses the KD-tree below (see docs/constraint.md for the measurement)
AUTO_BRUTE_FORCE_MIN_KEY_DIM = 40

SearchKind = Literal["auto", "kdtree", "brute", "torch"]


def set_kdtree_threads(n_threads: int) -> bool:
    """Set the number of OpenMP threads of pykdtree's queries (its own bundled OpenMP runtime).

    pykdtree parallelises each query over its points with OpenMP. For the small batches of a
    training step the parallel region costs more than it saves, and on a busy machine OpenMP's
    spin-waiting threads make small queries far slower (docs/constraint.md). Only pykdtree's
    runtime is changed: torch keeps its threads.

    :return: whether pykdtree's OpenMP runtime was found (``False`` for a build without OpenMP)
    """
    from threadpoolctl import ThreadpoolController

    found = False
    for library in ThreadpoolController().lib_controllers:
        if library.internal_api == "openmp" and "pykdtree" in str(library.filepath):
            library.set_num_threads(int(n_threads))
            found = True
    return found


#: dataset keys, mean, std, candidate lists and radii as tensors on one device
_DeviceTensors = tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor | None, th.Tensor | None]


class CandidateQuery(NamedTuple):
    """Queries with their candidate upper bounds (numpy arrays), see :meth:`DatasetConstraint.candidate_bounds`."""

    #: query keys ``[beta * s_hat, a]``, ``(B, key_dim)``
    keys: np.ndarray
    #: upper bound ``U >= d`` attained by a dataset key, ``(B,)``
    bound: np.ndarray
    #: dataset index of the key attaining ``U``, ``(B,)``
    nearest: np.ndarray
    #: ``U`` is the exact distance (no key outside the candidates can be closer), ``(B,)`` bool
    certified: np.ndarray


class DatasetConstraint:
    """Exact nearest-neighbour distance of ``(beta * s_hat, a)`` pairs to a dataset, and the cost ``h``.

    All public methods take observations and actions in the **environment's units** (the units of
    the dataset); actions are rescaled to ``[-1, 1]`` internally when ``action_space`` is given.
    Methods whose name ends in ``_scaled`` take actions already in ``[-1, 1]``.

    :param dataset: the offline dataset whose pairs define the support
    :param beta: weight of the state part of the key (``beta > 0``; 2.0 is the usual value)
    :param normalize_states: normalise states with the dataset mean and std (std floored at 1e-3)
    :param action_space: the environment's action space, used to rescale actions to ``[-1, 1]``;
        ``None`` means the actions already are in the key's units
    :param epsilon: tolerance of the cost; ``None`` calibrates it as the ``epsilon_percentile``-th
        percentile of the leave-one-out nearest-neighbour distances of dataset keys
    :param epsilon_percentile: percentile used by the calibration (default 90)
    :param d_max: distances are clipped at ``d_max`` in the value form of the cost (must exceed every
        tolerance); ``None`` uses ``epsilon + 2 * sqrt(action_dim)`` (the widest tolerance's): no pair at a
        dataset state is farther than the action box's diameter, so the clip only bounds costs off the data
    :param cost_kind: ``"value"`` (``h = min(d, d_max) - epsilon``) or ``"binary"`` (``h = 1[d > epsilon]``)
    :param epsilon2: a second, wider tolerance (DCRL-DFI's ``epsilon2 > epsilon``); ``None``: ``epsilon2_scale * epsilon``
    :param epsilon2_scale: ``epsilon2 / epsilon`` when ``epsilon2`` is ``None``; both ``None``: one tolerance only
    :param candidate_neighbours: ``K``, the nearest dataset states (by state) kept per dataset state as
        candidates of its queries, which certify most near-data queries exact without a KD-tree search (0:
        the trajectory window ``neighbour_window``, which certifies nothing). ``None``: 32 for states of at
        most :data:`AUTO_CANDIDATE_MAX_STATE_DIM` dimensions, or with the brute-force search for datasets of
        at most :data:`AUTO_CANDIDATE_MAX_BRUTE_BUILD` pairs, else 0 (build costs: docs/constraint.md)
    :param neighbour_window: with ``candidate_neighbours=0``, dataset pairs ``i - w .. i + w`` are the
        candidates (upper bounds) of a query at dataset state ``i``
    :param calibration_samples: number of dataset keys used for the epsilon calibration
    :param seed: seed of the calibration's subsample
    :param leafsize: leaf size of the KD-tree
    :param search: the exact search of :meth:`query` and of the uncertified training queries: ``"kdtree"``
        (pykdtree over a copy of the keys in leaf order, :class:`~sb3_dcrl.common.search.LeafOrderKDTree`),
        ``"brute"`` (a certified full scan by matrix products, faster for keys of many dimensions,
        :class:`~sb3_dcrl.common.search.BruteForceIndex`), ``"torch"`` (that scan with the keys on
        ``search_device``, e.g. the training GPU) or ``"auto"`` (``"brute"`` above
        :data:`AUTO_BRUTE_FORCE_MIN_KEY_DIM` key dimensions, else ``"kdtree"``); all are exact
    :param search_device: the device of ``search="torch"`` (default the CPU)
    :param kdtree_threads: OpenMP threads of pykdtree's queries (a process-wide setting, see
        :func:`set_kdtree_threads`); 1 by default, the fastest for training batches; ``None``
        leaves it as it is
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        beta: float = 2.0,
        normalize_states: bool = True,
        action_space: spaces.Box | None = None,
        epsilon: float | None = None,
        epsilon_percentile: float = 90.0,
        d_max: float | None = None,
        cost_kind: CostKind = "value",
        epsilon2: float | None = None,
        epsilon2_scale: float | None = None,
        candidate_neighbours: int | None = None,
        neighbour_window: int = 2,
        calibration_samples: int = 5_000,
        seed: int | None = 0,
        leafsize: int = 16,
        search: SearchKind = "auto",
        kdtree_threads: int | None = 1,
        search_device: th.device | str = "cpu",
    ) -> None:
        if not beta > 0:
            raise ValueError(f"beta must be > 0, got {beta}.")
        if search not in ("auto", "kdtree", "brute", "torch"):
            raise ValueError(f"search must be 'auto', 'kdtree', 'brute' or 'torch', got {search!r}.")
        if not 0.0 < epsilon_percentile <= 100.0:
            raise ValueError(f"epsilon_percentile must be in (0, 100], got {epsilon_percentile}.")
        if epsilon is not None and not np.isfinite(epsilon):
            raise ValueError(f"epsilon must be finite, got {epsilon}.")
        if neighbour_window < 0:
            raise ValueError(f"neighbour_window must be >= 0, got {neighbour_window}.")
        if cost_kind not in ("value", "binary"):
            raise ValueError(f"cost_kind must be 'value' or 'binary', got {cost_kind!r}.")
        if search == "auto":
            search = "brute" if dataset.obs_dim + dataset.action_dim > AUTO_BRUTE_FORCE_MIN_KEY_DIM else "kdtree"
        if candidate_neighbours is None:
            small_states = dataset.obs_dim <= AUTO_CANDIDATE_MAX_STATE_DIM
            affordable_scan = search in ("brute", "torch") and len(dataset) <= AUTO_CANDIDATE_MAX_BRUTE_BUILD
            candidate_neighbours = AUTO_CANDIDATES if small_states or affordable_scan else 0
        if candidate_neighbours < 0:
            raise ValueError(f"candidate_neighbours must be >= 0, got {candidate_neighbours}.")
        if kdtree_threads is not None:
            set_kdtree_threads(kdtree_threads)
        self.beta = float(beta)
        self.normalize_states = normalize_states
        self.action_space = action_space
        self.obs_dim = dataset.obs_dim
        self.action_dim = dataset.action_dim
        if action_space is not None and int(np.prod(action_space.shape)) != self.action_dim:
            raise ValueError(
                f"action_space has dimension {int(np.prod(action_space.shape))}, the dataset's actions {self.action_dim}."
            )

        if normalize_states:
            self.obs_mean = dataset.observations.mean(axis=0, dtype=np.float64).astype(np.float32)
            std = dataset.observations.std(axis=0, dtype=np.float64).astype(np.float32)
            self.obs_std = np.maximum(std, STD_FLOOR).astype(np.float32)
        else:
            self.obs_mean = np.zeros(self.obs_dim, dtype=np.float32)
            self.obs_std = np.ones(self.obs_dim, dtype=np.float32)

        #: dataset actions in the key's units, ``(N, action_dim)``
        self.scaled_actions = self.scale_actions(dataset.actions)
        #: dataset keys ``[beta * s_hat, a]``, ``(N, obs_dim + action_dim)``: the one copy of the data
        self.dataset_keys = np.ascontiguousarray(self._keys_scaled(dataset.observations, self.scaled_actions))
        #: the search in use, ``"kdtree"``, ``"brute"`` or ``"torch"``
        self.search: SearchKind = search
        #: the device of the full scan (the CPU unless ``search="torch"``)
        self.search_device = th.device(search_device) if search == "torch" else th.device("cpu")
        #: the exact nearest-neighbour index over :attr:`dataset_keys` (same ``query`` call either way); the
        #: KD-tree holds the keys in leaf order, a second copy (same answers, faster: docs/constraint.md)
        self.tree: LeafOrderKDTree | BruteForceIndex = (
            LeafOrderKDTree(self.dataset_keys, leafsize=leafsize)
            if search == "kdtree"
            else BruteForceIndex(self.dataset_keys, device=self.search_device)
        )
        self.epsilon_percentile = float(epsilon_percentile)
        #: the cost form of :meth:`cost_from_distance`
        self.cost_kind: CostKind = cost_kind
        self.epsilon = float(epsilon) if epsilon is not None else self.calibrate_epsilon(calibration_samples, seed)
        #: the wider tolerance, or ``None``
        self.epsilon2 = float(epsilon2) if epsilon2 is not None else None
        if epsilon2 is None and epsilon2_scale is not None:
            self.epsilon2 = epsilon2_scale * self.epsilon
        if self.epsilon2 is not None and not self.epsilon < self.epsilon2:
            raise ValueError(f"epsilon1 must be < epsilon2, got {self.epsilon:.4g} and {self.epsilon2:.4g}.")
        #: the tolerances, narrowest first: ``(epsilon,)`` or ``(epsilon, epsilon2)``
        self.epsilons: tuple[float, ...] = (self.epsilon,) if self.epsilon2 is None else (self.epsilon, self.epsilon2)
        self.d_max = self.epsilons[-1] + float(2.0 * np.sqrt(self.action_dim)) if d_max is None else float(d_max)
        if not self.d_max > self.epsilon:
            raise ValueError(
                f"d_max ({self.d_max:.4g}) must exceed epsilon ({self.epsilon:.4g}): otherwise h = min(d, d_max) - epsilon "
                "is never positive and the constraint never fires. Raise d_max, lower epsilon or beta."
            )
        if not self.d_max > self.epsilons[-1]:
            raise ValueError(f"d_max ({self.d_max:.4g}) must exceed epsilon2 ({self.epsilons[-1]:.4g}).")

        # Candidate pairs for queries at (or near) dataset states.
        self.neighbour_window = int(neighbour_window)
        self.candidate_neighbours = min(int(candidate_neighbours), len(self.dataset_keys))
        #: ``(N, K)`` the ``K`` nearest dataset states of each dataset state (itself included), or ``None``
        self.neighbour_index: np.ndarray | None = None
        #: ``(N,)`` state distance (key units) of the ``K``-th of them: no other key's state part is closer
        self.neighbour_radius: np.ndarray | None = None
        #: seconds spent building the candidate lists
        self.setup_seconds = 0.0
        if self.candidate_neighbours > 0:
            # One large query: all cores help (pykdtree's OpenMP), then back to the query setting.
            if kdtree_threads is not None:
                set_kdtree_threads(os.cpu_count() or 1)
            self._build_neighbour_lists(leafsize)
            if kdtree_threads is not None:
                set_kdtree_threads(kdtree_threads)
        self._torch_cache: dict[th.device, _DeviceTensors] = {}
        #: counters of :meth:`refine`: queries, those certified by their candidates, and those whose
        #: nearest key was not a candidate (found by the KD-tree)
        self.refined_count = 0
        self.certified_count = 0
        self.tree_improved_count = 0

    def _build_neighbour_lists(self, leafsize: int, chunk: int = 65_536) -> None:
        """The ``K`` nearest dataset states of every dataset state, by a KD-tree over the state parts."""
        start = time.perf_counter()
        n, k = len(self.dataset_keys), self.candidate_neighbours
        states = np.ascontiguousarray(self.dataset_keys[:, : self.obs_dim])
        # The full scan builds the lists in N^2 work: on an accelerator, or where asked for on the CPU.
        scan = self.search == "brute" or (self.search == "torch" and self.search_device.type != "cpu")
        state_tree = BruteForceIndex(states, device=self.search_device) if scan else LeafOrderKDTree(states, leafsize)
        # Queries in the tree's leaf order: consecutive queries read the same leaves (same answers, faster).
        query_order = state_tree.order if isinstance(state_tree, LeafOrderKDTree) else np.arange(n)
        index = np.empty((n, k), dtype=np.int32)
        radius = np.empty(n, dtype=np.float32)
        if scan:
            chunk = min(chunk, 4096)  # a full scan per chunk: show progress sooner
        chunks = range(0, n, chunk)
        if n > 4 * chunk:  # a few seconds per chunk: show progress
            from tqdm.auto import tqdm

            chunks = tqdm(chunks, desc=f"candidate lists (K={k})", unit="chunk", leave=False)
        for lo in chunks:
            rows = query_order[lo : lo + chunk]
            dist, idx = state_tree.query(states[rows], k=k)
            dist, idx = dist.reshape(-1, k), idx.reshape(-1, k)
            index[rows] = idx
            # With K = N no key lies outside the list: every bound is certified.
            radius[rows] = np.inf if k == n else dist[:, -1]
        self.neighbour_index, self.neighbour_radius = index, radius
        self.setup_seconds = time.perf_counter() - start

    # ------------------------------------------------------------------------------------------ keys
    def __len__(self) -> int:
        return len(self.dataset_keys)

    @property
    def key_dim(self) -> int:
        return self.obs_dim + self.action_dim

    def scale_actions(self, actions: np.ndarray) -> np.ndarray:
        """Rescale environment actions to ``[-1, 1]`` (identity when no action space was given)."""
        actions = np.asarray(actions, dtype=np.float32).reshape(-1, self.action_dim)
        if self.action_space is None:
            return actions
        low = self.action_space.low.reshape(-1).astype(np.float32)
        high = self.action_space.high.reshape(-1).astype(np.float32)
        if np.all(low == -1.0) and np.all(high == 1.0):
            return actions
        return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """``s_hat = (s - mean) / std`` with the dataset statistics."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        return (obs - self.obs_mean) / self.obs_std

    def _keys_scaled(self, obs: np.ndarray, scaled_actions: np.ndarray) -> np.ndarray:
        state_part = self.beta * self.normalize_obs(obs)
        return np.concatenate([state_part, np.asarray(scaled_actions, dtype=np.float32)], axis=1).astype(np.float32)

    def keys(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Key vectors ``[beta * s_hat, a]`` of the pairs, ``(n, obs_dim + action_dim)``."""
        obs, actions = self._check_pairs(obs, actions)
        return self._keys_scaled(obs, self.scale_actions(actions))

    # ------------------------------------------------------------------------------------------ queries
    def query(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact nearest dataset key of each pair: ``(distances, dataset indices)``."""
        obs, actions = self._check_pairs(obs, actions)
        return self.query_scaled(obs, self.scale_actions(actions))

    def query_scaled(self, obs: np.ndarray, scaled_actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`query`, with actions already in ``[-1, 1]``."""
        keys = np.ascontiguousarray(self._keys_scaled(obs, scaled_actions))
        dist, idx = self.tree.query(keys, k=1)
        return dist.astype(np.float32), idx.astype(np.int64)

    def distance(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Exact point-to-set distance ``d(s, a)`` of each pair to the dataset keys, ``(n,)``."""
        return self.query(obs, actions)[0]

    def nearest_actions(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Action (environment units) of the nearest dataset key of each pair, ``(n, action_dim)``."""
        _, idx = self.query(obs, actions)
        return self.unscale_actions(self.scaled_actions[idx])

    def unscale_actions(self, scaled_actions: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`scale_actions`."""
        if self.action_space is None:
            return scaled_actions
        low = self.action_space.low.reshape(-1).astype(np.float32)
        high = self.action_space.high.reshape(-1).astype(np.float32)
        return (low + 0.5 * (scaled_actions + 1.0) * (high - low)).astype(np.float32)

    def cost(
        self, obs: np.ndarray, actions: np.ndarray, epsilon: float | None = None, kind: CostKind | None = None
    ) -> np.ndarray:
        """Violation cost ``h`` of each pair: ``h > 0`` out of distribution, ``h <= 0`` in distribution.

        :param epsilon: tolerance (defaults to :attr:`epsilon`)
        :param kind: ``"value"``: ``min(d, d_max) - epsilon``; ``"binary"``: ``1[d > epsilon]``
            (defaults to :attr:`cost_kind`)
        """
        return self.cost_from_distance(self.distance(obs, actions), epsilon, kind)

    def cost_from_distance(
        self, distance: np.ndarray | th.Tensor, epsilon: float | None = None, kind: CostKind | None = None
    ) -> Any:
        """The cost ``h`` of distances (numpy or torch, same type out), with the constraint's own
        :attr:`epsilon`, :attr:`d_max` and :attr:`cost_kind` unless given."""
        eps = self.epsilon if epsilon is None else float(epsilon)
        kind = self.cost_kind if kind is None else kind
        if kind == "value":
            if isinstance(distance, th.Tensor):
                return th.clamp(distance, max=self.d_max) - eps
            return (np.minimum(distance, self.d_max) - eps).astype(np.float32)
        if kind == "binary":
            if isinstance(distance, th.Tensor):
                return (distance > eps).to(distance.dtype)
            return (np.asarray(distance) > eps).astype(np.float32)
        raise ValueError(f"Unknown cost kind {kind!r}: use 'value' or 'binary'.")

    # ------------------------------------------------------------------------------------------ training path
    def distance_at_indices(
        self, state_indices: th.Tensor, scaled_actions: th.Tensor, bound_groups: int = 1
    ) -> tuple[th.Tensor, th.Tensor]:
        """Exact distance of ``(s_i, a)`` for dataset states ``s_i`` given by index, with actions in ``[-1, 1]``.

        Exactness: the candidates give an upper bound ``U`` that a dataset key attains, so ``d <= U``.
        A query is *certified* when no key outside its candidates can be closer than ``U`` (see
        :meth:`candidate_bounds`); then ``d = U``. The others go to the KD-tree with
        ``distance_upper_bound >= U`` (queries may be grouped by bound, ``bound_groups``), which
        returns the nearest key closer than its bound, if any. Hence ``d = min(tree, U)``.
        The two halves are :meth:`candidate_bounds` (torch, on the training device) and
        :meth:`refine` (KD-tree, releases the GIL), so that a caller can run them apart.

        :param state_indices: ``(B,)`` dataset indices of the query states
        :param scaled_actions: ``(B, action_dim)`` query actions in ``[-1, 1]`` (any device)
        :param bound_groups: number of groups of uncertified queries that share one upper bound
        :return: ``(distances (B,), nearest dataset indices (B,))`` on the actions' device
        """
        dist, nearest = self.refine(*self.candidate_bounds(state_indices, scaled_actions), bound_groups=bound_groups)
        device = scaled_actions.device
        return th.as_tensor(dist, device=device), th.as_tensor(nearest, device=device)

    def candidate_bounds(
        self, state_indices: th.Tensor, scaled_actions: th.Tensor, obs: th.Tensor | None = None
    ) -> CandidateQuery:
        """Query keys, the candidate upper bound ``U``, the candidate attaining it and its certificate.

        Candidates of a query centred at dataset index ``i`` are the ``K`` nearest dataset states of
        ``s_i`` (``candidate_neighbours``), or the trajectory window ``i - w .. i + w`` when ``K = 0``.
        Any dataset key bounds the distance from above, so ``U`` is valid for any query. It is
        certified exact when ``U <= r_i - delta``: every key outside the list has a state part at
        least ``r_i`` (the state distance of the ``K``-th neighbour) from ``s_i``, hence at least
        ``r_i - delta`` from the query's state part, ``delta`` being the query state's distance to
        ``s_i`` (0 at a dataset state; triangle inequality).

        :param state_indices: ``(B,)`` dataset indices: the query states (when ``obs`` is ``None``)
            and the centres of the candidate lists
        :param scaled_actions: ``(B, action_dim)`` query actions in ``[-1, 1]``
        :param obs: ``(B, obs_dim)`` query states in the environment's units, when they are not the
            dataset states ``state_indices`` (e.g. model states)
        """
        device = scaled_actions.device
        keys_t, mean_t, std_t, index_t, radius_t = self._torch_tensors(device)
        idx = state_indices.to(device=device, dtype=th.long)
        with th.no_grad():
            if index_t is None:
                offsets = th.arange(-self.neighbour_window, self.neighbour_window + 1, device=device)
                cand = (idx[:, None] + offsets[None, :]).clamp_(0, len(self) - 1)
            else:
                cand = index_t.index_select(0, idx).long()
            # index_select, not keys_t[idx]: the same rows, gathered about 3x faster on the CPU.
            centre_state = keys_t.index_select(0, idx)[:, : self.obs_dim]
            if obs is None:
                state_part = centre_state
            else:
                state_part = self.beta * (obs.detach().float().to(device) - mean_t) / std_t
            query_keys = th.cat([state_part, scaled_actions.detach().float()], dim=1)
            cand_keys = keys_t.index_select(0, cand.reshape(-1)).reshape(*cand.shape, keys_t.shape[1])
            cand_dist = th.linalg.vector_norm(cand_keys - query_keys[:, None, :], dim=2)
            bound, best = cand_dist.min(dim=1)
            nearest = cand.gather(1, best[:, None])[:, 0]
            if radius_t is None:
                certified = th.zeros_like(bound, dtype=th.bool)
            else:
                reach = radius_t.index_select(0, idx)
                if obs is not None:
                    reach = reach - th.linalg.vector_norm(state_part - centre_state, dim=1)
                # The margin covers float32 rounding between the two computations of a distance.
                certified = bound <= reach * (1.0 - 1e-5) - 1e-6
        return CandidateQuery(query_keys.cpu().numpy(), bound.cpu().numpy(), nearest.cpu().numpy(), certified.cpu().numpy())

    def refine(
        self,
        query_keys: np.ndarray,
        bound: np.ndarray,
        nearest: np.ndarray,
        certified: np.ndarray | None = None,
        bound_groups: int = 1,
        clip: float | None = None,
        skip: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact distances from candidate bounds: KD-tree search, for the uncertified queries only,
        of keys closer than each bound. Returns ``(distances, nearest dataset indices)``.

        :param clip: when given, the distances are exact up to ``clip`` and a larger one is reported as
            ``clip`` (its index is then of a key at least that far): ``min(d, clip)`` is exact. With
            ``clip = d_max`` the cost ``h`` is exact, and the search of a query far from the data stops at
            ``d_max`` instead of finding its nearest key.
        :param skip: queries left out of the search: they keep their (clipped) bound, an upper bound of the
            distance only, and count as neither certified nor searched (the caller knows it needs no more)
        """
        if clip is not None:
            bound = np.minimum(bound, np.float32(clip))
        dist = bound.astype(np.float32).copy()
        nearest = nearest.astype(np.int64).copy()
        certified = np.zeros(len(bound), dtype=bool) if certified is None else np.asarray(certified, dtype=bool)
        skip = np.zeros(len(bound), dtype=bool) if skip is None else np.asarray(skip, dtype=bool)
        todo = np.flatnonzero(~certified & ~skip)
        order = todo[np.argsort(bound[todo])]
        for group in np.array_split(order, max(1, min(bound_groups, len(order)))):
            if len(group) == 0:
                continue
            if isinstance(self.tree, LeafOrderKDTree):
                # Near queries one after another, by the tree position of their candidate (same answers, faster).
                group = group[np.argsort(self.tree.rank[nearest[group]], kind="stable")]
            # The margin covers float32 rounding between the two computations of a distance.
            upper = float(bound[group].max()) * (1.0 + 1e-6) + 1e-12
            if upper <= 1e-12:
                continue  # every query of the group sits on a dataset key: distance 0
            d, i = self.tree.query(np.ascontiguousarray(query_keys[group]), k=1, distance_upper_bound=upper)
            found = np.isfinite(d) & (d < dist[group])
            dist[group[found]] = d[found]
            nearest[group[found]] = i[found]
            self.tree_improved_count += int(found.sum())
        self.refined_count += len(bound) - int(skip.sum())
        self.certified_count += int(certified.sum())
        return dist, nearest

    def _torch_tensors(self, device: th.device) -> _DeviceTensors:
        if device not in self._torch_cache:
            # On the CPU the tensors share memory with the numpy arrays (no copy).
            index, radius = self.neighbour_index, self.neighbour_radius
            self._torch_cache[device] = (
                th.as_tensor(self.dataset_keys, device=device),
                th.as_tensor(self.obs_mean, device=device),
                th.as_tensor(self.obs_std, device=device),
                None if index is None else th.as_tensor(index, device=device),
                None if radius is None else th.as_tensor(radius, device=device),
            )
        return self._torch_cache[device]

    # ------------------------------------------------------------------------------------------ calibration
    def calibrate_epsilon(self, n_samples: int = 20_000, seed: int | None = 0) -> float:
        """The ``epsilon_percentile``-th percentile of leave-one-out nearest-neighbour distances.

        For a subsample of dataset keys, the distance to the nearest *other* dataset key (a
        duplicate counts, at distance 0). With a single key the calibration is undefined and raises.
        """
        n = len(self)
        if n < 2:
            raise ValueError("epsilon calibration needs at least 2 dataset pairs; pass epsilon explicitly.")
        rng = np.random.default_rng(seed)
        sample = rng.choice(n, size=min(n, n_samples), replace=False) if n > n_samples else np.arange(n)
        if isinstance(self.tree, LeafOrderKDTree):
            sample = sample[np.argsort(self.tree.rank[sample])]  # near queries one after another (faster)
        dist, _ = self.tree.query(np.ascontiguousarray(self.dataset_keys[sample]), k=2)
        loo = dist[:, 1].astype(np.float64)
        return float(np.percentile(loo, self.epsilon_percentile))

    # ------------------------------------------------------------------------------------------ helpers
    def _check_pairs(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        obs = obs.reshape(1, -1) if obs.ndim == 1 else obs.reshape(len(obs), -1)
        actions = actions.reshape(1, -1) if actions.ndim == 1 else actions.reshape(len(actions), -1)
        if obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs have dimension {obs.shape[1]}, the dataset's observations {self.obs_dim}.")
        if actions.shape[1] != self.action_dim:
            raise ValueError(f"actions have dimension {actions.shape[1]}, the dataset's actions {self.action_dim}.")
        if len(obs) != len(actions):
            raise ValueError(f"Length mismatch: {len(obs)} observations but {len(actions)} actions.")
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(actions))):
            raise ValueError("obs and actions must be finite (found NaN or inf).")
        return obs, actions
