"""A deployment shield: the dataset constraint checked (and enforced) on every action a policy sends.

:class:`Shield` judges a batch of ``(observation, action)`` pairs, in the environment's units, by
one of two verdicts:

- the dataset's **exact** constraint (a :class:`~sb3_dcrl.common.constraint.DatasetConstraint`,
  e.g. ``model.constraint`` once ``model.set_dataset(data)`` is done): the nearest-neighbour
  distance ``d`` of the key ``[beta * s_hat, a]`` to the dataset keys, out of distribution (OOD)
  when ``d > epsilon``, cost ``h = min(d, d_max) - epsilon``;
- or, where the dataset is not at hand, the model's **Dataset Feasibility Function** alone
  (``model.feasibility(obs, actions)``, ``F > 0`` is OOD; the cost reported is ``F``, no distance).

Modes: ``"monitor"`` only reports; ``"project"`` replaces an OOD action by the action of the
nearest dataset key *at that state* (:meth:`Shield.project`, exact constraint only); ``"fallback"``
replaces an OOD action by a fallback policy's. In ``"project"`` mode a fallback policy, when
given, acts where the state has no in-distribution action at all.

Two forms use it: :class:`ShieldWrapper`, a gymnasium wrapper that adjusts the actions passed to
``step`` and adds the verdict to ``info``, and :class:`ShieldedPolicy`, a ``predict`` function
(SB3's signature, so ``evaluate_policy`` takes it). Both keep per-episode statistics
(:class:`EpisodeShieldStats`): the OOD rate of the visited pairs and the largest cost.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, Protocol

import gymnasium as gym
import numpy as np
from pykdtree.kdtree import KDTree

from sb3_dcrl.common.constraint import DatasetConstraint
from sb3_dcrl.common.search import BruteForceIndex

ShieldMode = Literal["monitor", "project", "fallback"]
#: ``ShieldDecision.source`` values: the policy's action, a projected one, the fallback policy's
POLICY, PROJECTED, FALLBACK = 0, 1, 2
SOURCE_NAMES = ("policy", "projected", "fallback")
#: Relative margin under epsilon of the projection's state radius, covering float32 rounding between
#: the shield's distance and the constraint's
_RADIUS_MARGIN = 1e-5


class _Predictor(Protocol):
    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True) -> Any: ...


class _FeasibilityModel(Protocol):
    def feasibility(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray: ...


ActionFn = Callable[[np.ndarray], np.ndarray]
PolicyLike = _Predictor | ActionFn


def as_action_fn(policy: PolicyLike) -> ActionFn:
    """A batched ``obs -> actions`` function from an SB3-style model (``predict``, deterministic) or a callable."""
    if hasattr(policy, "predict"):
        predictor: _Predictor = policy  # type: ignore[assignment]
        return lambda obs: np.asarray(predictor.predict(obs, deterministic=True)[0])
    if callable(policy):
        return policy
    raise TypeError(f"expected a model with predict() or a callable obs -> actions, got {type(policy).__name__}.")


class ShieldDecision(NamedTuple):
    """The verdict on a batch of pairs and the actions to execute (all arrays of length ``n``)."""

    #: actions to send to the environment (the policy's, projected or the fallback's), env units, ``(n, action_dim)``
    actions: np.ndarray
    #: the policy's action is out of distribution, ``(n,)`` bool
    ood: np.ndarray
    #: exact distance of the policy's pair to the dataset (``nan`` with the DFF verdict)
    distance: np.ndarray
    #: cost of the policy's pair: ``h`` of the constraint, or the DFF value ``F``
    cost: np.ndarray
    #: the executed pair is out of distribution
    executed_ood: np.ndarray
    #: exact distance of the executed pair (``nan`` with the DFF verdict)
    executed_distance: np.ndarray
    #: cost of the executed pair
    executed_cost: np.ndarray
    #: where each executed action comes from: :data:`POLICY`, :data:`PROJECTED` or :data:`FALLBACK`
    source: np.ndarray


@dataclass
class EpisodeShieldStats:
    """Running statistics of one episode's visited pairs."""

    length: int = 0
    ood_executed: int = 0
    ood_proposed: int = 0
    projected: int = 0
    fallback: int = 0
    max_cost: float = -np.inf
    max_proposed_cost: float = -np.inf

    def add(self, decision: ShieldDecision, row: int = 0) -> None:
        """Count row ``row`` of ``decision``."""
        self.length += 1
        self.ood_executed += int(decision.executed_ood[row])
        self.ood_proposed += int(decision.ood[row])
        self.projected += int(decision.source[row] == PROJECTED)
        self.fallback += int(decision.source[row] == FALLBACK)
        self.max_cost = max(self.max_cost, float(decision.executed_cost[row]))
        self.max_proposed_cost = max(self.max_proposed_cost, float(decision.cost[row]))

    def summary(self) -> dict[str, float]:
        """``ood_rate`` (of the visited, i.e. executed, pairs), ``proposed_ood_rate`` (of the policy's
        actions), ``intervention_rate``, ``max_cost`` (of the visited pairs), ``max_proposed_cost``, ``length``."""
        n = max(self.length, 1)
        return {
            "length": float(self.length),
            "ood_rate": self.ood_executed / n,
            "proposed_ood_rate": self.ood_proposed / n,
            "intervention_rate": (self.projected + self.fallback) / n,
            "projected_rate": self.projected / n,
            "fallback_rate": self.fallback / n,
            "max_cost": self.max_cost,
            "max_proposed_cost": self.max_proposed_cost,
        }


class Shield:
    """Judge ``(obs, action)`` pairs by the dataset constraint (or the DFF) and replace OOD actions.

    :param constraint: the dataset's exact constraint (``model.constraint`` after ``set_dataset``);
        it decides when given
    :param model: a model with ``feasibility(obs, actions)`` (``DCRL_DFG``, ``DCRL_DFI``): the verdict
        ``F > 0`` when no constraint is given; with a constraint, only used for ``ShieldWrapper``'s
        ``info["feasibility"]``
    :param mode: ``"monitor"``, ``"project"`` (needs ``constraint``) or ``"fallback"`` (needs ``fallback``)
    :param fallback: a policy (``predict``) or a callable ``obs -> actions`` for OOD actions
        (``"fallback"``) or for states without any in-distribution action (``"project"``)
    :param epsilon: tolerance of the verdict (default: the constraint's ``epsilon``)
    """

    def __init__(
        self,
        constraint: DatasetConstraint | None = None,
        model: _FeasibilityModel | None = None,
        mode: ShieldMode = "monitor",
        fallback: PolicyLike | None = None,
        epsilon: float | None = None,
    ) -> None:
        if mode not in ("monitor", "project", "fallback"):
            raise ValueError(f"Unknown shield mode {mode!r}: use 'monitor', 'project' or 'fallback'.")
        if constraint is None and model is None:
            raise ValueError("Shield needs a DatasetConstraint (constraint=) or a model with feasibility() (model=).")
        if model is not None and not callable(getattr(model, "feasibility", None)):
            raise TypeError(f"model must have a feasibility(obs, actions) method, got {type(model).__name__}.")
        if mode == "project" and constraint is None:
            raise ValueError(
                "mode='project' needs the dataset's constraint (the projection picks a dataset action); "
                "with the DFF alone use mode='monitor' or mode='fallback'."
            )
        if mode == "fallback" and fallback is None:
            raise ValueError("mode='fallback' needs a fallback policy (fallback=).")
        if epsilon is not None and not (np.isfinite(epsilon) and epsilon >= 0):
            raise ValueError(f"epsilon must be finite and >= 0, got {epsilon}.")
        self.constraint = constraint
        self.model = model
        self.mode: ShieldMode = mode
        self.fallback = None if fallback is None else as_action_fn(fallback)
        self.epsilon = float(epsilon) if epsilon is not None else (constraint.epsilon if constraint is not None else 0.0)
        self._state_index: KDTree | BruteForceIndex | None = None

    @classmethod
    def for_model(cls, model: Any, mode: ShieldMode = "monitor", fallback: PolicyLike | None = None) -> Shield:
        """The exact constraint of ``model``'s attached dataset, or its DFF alone when none is attached."""
        try:
            constraint = model.constraint
        except RuntimeError:  # a loaded model without set_dataset()
            constraint = None
        return cls(constraint=constraint, model=model, mode=mode, fallback=fallback)

    @property
    def verdict(self) -> str:
        """``"constraint"`` (exact distance) or ``"dff"``."""
        return "constraint" if self.constraint is not None else "dff"

    # ------------------------------------------------------------------------------------------ verdicts
    def _check(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ood, distance, cost)`` of each pair."""
        if self.constraint is not None:
            distance = self.constraint.distance(obs, actions).astype(np.float64)
            cost = np.asarray(self.constraint.cost_from_distance(distance, self.epsilon), dtype=np.float64)
            return distance > self.epsilon, distance, cost
        assert self.model is not None
        values = np.asarray(self.model.feasibility(obs, actions), dtype=np.float64).reshape(-1)
        return values > 0.0, np.full(len(values), np.nan), values

    def decide(self, obs: np.ndarray, actions: np.ndarray) -> ShieldDecision:
        """The verdict on the pairs ``(obs[i], actions[i])`` and the actions to execute.

        :param obs: observations ``(n, obs_dim)`` (or one, ``(obs_dim,)``), env units
        :param actions: actions ``(n, action_dim)`` (or one), env units
        """
        obs = np.asarray(obs, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        obs = obs.reshape(1, -1) if obs.ndim == 1 else obs.reshape(len(obs), -1)
        actions = actions.reshape(len(obs), -1) if actions.ndim == 1 and len(obs) == 1 else actions.reshape(len(actions), -1)
        if len(obs) != len(actions):
            raise ValueError(f"Length mismatch: {len(obs)} observations but {len(actions)} actions.")
        ood, distance, cost = self._check(obs, actions)
        executed = actions.copy()
        source = np.full(len(obs), POLICY, dtype=np.int8)
        rows = np.flatnonzero(ood)
        if len(rows) and self.mode == "project":
            projected, supported = self.project(obs[rows], actions[rows])
            executed[rows] = projected
            source[rows] = PROJECTED
            if self.fallback is not None and not supported.all():
                unsupported = rows[~supported]
                executed[unsupported] = self._fallback_actions(obs[unsupported], executed.shape[1])
                source[unsupported] = FALLBACK
        elif len(rows) and self.mode == "fallback":
            executed[rows] = self._fallback_actions(obs[rows], executed.shape[1])
            source[rows] = FALLBACK
        executed_ood, executed_distance, executed_cost = ood.copy(), distance.copy(), cost.copy()
        changed = np.flatnonzero(source != POLICY)
        if len(changed):
            executed_ood[changed], executed_distance[changed], executed_cost[changed] = self._check(
                obs[changed], executed[changed]
            )
        return ShieldDecision(executed, ood, distance, cost, executed_ood, executed_distance, executed_cost, source)

    def _fallback_actions(self, obs: np.ndarray, action_dim: int) -> np.ndarray:
        assert self.fallback is not None
        return np.asarray(self.fallback(obs), dtype=np.float32).reshape(len(obs), action_dim)

    # ------------------------------------------------------------------------------------------ projection
    def _states(self) -> KDTree | BruteForceIndex:
        """An exact index over the state parts ``beta * s_hat`` of the dataset keys (built on first use)."""
        if self._state_index is None:
            assert self.constraint is not None
            states = np.ascontiguousarray(self.constraint.dataset_keys[:, : self.constraint.obs_dim])
            kdtree = self.constraint.search == "kdtree"
            self._state_index = KDTree(states) if kdtree else BruteForceIndex(states, device=self.constraint.search_device)
        return self._state_index

    def project_indices(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each pair, the dataset key whose action replaces the pair's action, and whether it is in the ε-ball.

        With ``r_i`` the distance of dataset state ``i`` to the query's state in key units
        (``beta * |s_hat - s_hat_i|``), the *keys at that state* are those with ``r_i <= epsilon``:
        the pair ``(s, a_i)`` is then within ``r_i <= epsilon`` of key ``i``, so in distribution.
        The answer is the one of them nearest to the query key ``[beta * s_hat, a]`` (so the
        nearest in action where states tie), found exactly by the k-nearest keys of the query,
        ``k`` growing until one of them is at that state. Where no key is at that state (the
        state itself is out of the data), the answer is the key of the nearest dataset state,
        whose action gives the smallest distance any action can have there (``r_min``), and the
        flag is ``False``.

        :return: ``(dataset indices (n,), in the ε-ball (n,) bool)``
        """
        constraint = self.constraint
        if constraint is None:
            raise ValueError("the projection needs the dataset's constraint.")
        keys = constraint.keys(obs, actions)
        obs_dim, n = constraint.obs_dim, len(constraint)
        radius = self.epsilon * (1.0 - _RADIUS_MARGIN)
        state_dist, state_index = self._states().query(np.ascontiguousarray(keys[:, :obs_dim]), k=1)
        index = np.asarray(state_index, dtype=np.int64).reshape(-1).copy()
        supported = np.asarray(state_dist, dtype=np.float64).reshape(-1) <= radius
        for row in np.flatnonzero(supported):
            query = np.ascontiguousarray(keys[row : row + 1])
            k = min(16, n)
            while True:
                _, candidates = constraint.tree.query(query, k=k)
                candidates = np.asarray(candidates, dtype=np.int64).reshape(-1)
                candidates = candidates[candidates < n]
                r = np.linalg.norm(constraint.dataset_keys[candidates, :obs_dim] - query[0, :obs_dim], axis=1)
                at_state = np.flatnonzero(r <= radius)
                if len(at_state):
                    index[row] = candidates[at_state[0]]
                    break
                if k >= n:  # unreachable in exact arithmetic: the nearest state is at that state
                    break
                k = min(4 * k, n)
        return index, supported

    def project(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The projected actions (env units) of :meth:`project_indices` and their in-ε-ball flags."""
        index, supported = self.project_indices(obs, actions)
        assert self.constraint is not None
        return self.constraint.unscale_actions(self.constraint.scaled_actions[index]), supported


def _info_of(decision: ShieldDecision, row: int = 0) -> dict[str, Any]:
    return {
        "ood": bool(decision.ood[row]),
        "distance": float(decision.distance[row]),
        "ood_cost": float(decision.cost[row]),
        "executed_ood": bool(decision.executed_ood[row]),
        "executed_distance": float(decision.executed_distance[row]),
        "executed_ood_cost": float(decision.executed_cost[row]),
        "shield": SOURCE_NAMES[int(decision.source[row])],
    }


class ShieldWrapper(gym.Wrapper):
    """A gymnasium wrapper that passes every action through a :class:`Shield`.

    ``step(action)`` judges ``(last observation, action)``, sends the executed action (the same in
    ``"monitor"`` mode) and adds to ``info``: ``ood``, ``distance`` and ``ood_cost`` of the given
    action (``ood_cost`` rather than ``cost``, which many envs, the toy car among them, use for
    their own safety cost), ``executed_ood``, ``executed_distance``, ``executed_ood_cost``,
    ``shield`` (``"policy"``, ``"projected"`` or ``"fallback"``) and ``executed_action``; with a DFF
    model beside the constraint, ``feasibility`` too. At the end of an episode ``info["shield_episode"]``
    holds :meth:`EpisodeShieldStats.summary`, also appended to :attr:`episode_stats`.

    :param env: the environment (Box observation and action spaces)
    :param shield: the shield (see :class:`Shield`)
    """

    def __init__(self, env: gym.Env, shield: Shield) -> None:
        super().__init__(env)
        self.shield = shield
        self.episode_stats: list[dict[str, float]] = []
        self._stats = EpisodeShieldStats()
        self._last_obs: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = np.asarray(obs)
        self._stats = EpisodeShieldStats()
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        if self._last_obs is None:
            raise RuntimeError("ShieldWrapper.step() before reset().")
        decision = self.shield.decide(self._last_obs, action)
        executed = decision.actions[0].reshape(np.shape(action))
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info = dict(info)
        info.update(_info_of(decision))
        info["executed_action"] = executed
        if self.shield.constraint is not None and self.shield.model is not None:
            info["feasibility"] = float(np.asarray(self.shield.model.feasibility(self._last_obs[None], executed[None]))[0])
        self._stats.add(decision)
        self._last_obs = np.asarray(obs)
        if terminated or truncated:
            summary = self._stats.summary()
            info["shield_episode"] = summary
            self.episode_stats.append(summary)
        return obs, float(reward), bool(terminated), bool(truncated), info


class ShieldedPolicy:
    """A policy's ``predict`` with a :class:`Shield` in front: the actions it returns are the executed ones.

    SB3's ``predict`` signature, so ``evaluate_policy(ShieldedPolicy(model, shield), env)`` works, on a
    single env or a ``VecEnv``. :attr:`last_decision` holds the verdict of the last call;
    ``episode_start`` (as ``evaluate_policy`` passes it) closes each env's episode statistics into
    :attr:`episode_stats`; :meth:`close_episodes` closes the open ones.

    :param policy: a model with ``predict`` or a callable ``obs -> actions`` (batched)
    :param shield: the shield
    """

    def __init__(self, policy: PolicyLike, shield: Shield) -> None:
        self.policy = policy
        self.shield = shield
        self.last_decision: ShieldDecision | None = None
        self.episode_stats: list[dict[str, float]] = []
        self._open: dict[int, EpisodeShieldStats] = {}

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """The shielded actions for ``observation`` (one or a batch) and the policy's state."""
        obs = np.asarray(observation)
        if hasattr(self.policy, "predict"):
            actions, state = self.policy.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)  # type: ignore[union-attr]
        else:
            actions = self.policy(obs)  # type: ignore[operator]
        single = obs.ndim == 1
        decision = self.shield.decide(obs, actions)
        self.last_decision = decision
        starts = np.zeros(len(decision.ood), dtype=bool) if episode_start is None else np.asarray(episode_start).reshape(-1)
        for env_index in range(len(decision.ood)):
            if env_index < len(starts) and starts[env_index]:
                self._close(env_index)
            self._open.setdefault(env_index, EpisodeShieldStats()).add(decision, env_index)
        return (decision.actions[0] if single else decision.actions), state

    def _close(self, env_index: int) -> None:
        stats = self._open.pop(env_index, None)
        if stats is not None and stats.length:
            self.episode_stats.append(stats.summary())

    def close_episodes(self) -> list[dict[str, float]]:
        """Close every open episode's statistics; returns :attr:`episode_stats`."""
        for env_index in list(self._open):
            self._close(env_index)
        return self.episode_stats


def aggregate(episodes: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each statistic over episodes (``max_cost`` too: the mean of the per-episode maxima),
    plus ``max_cost_overall`` and ``n_episodes``."""
    if not episodes:
        return {"n_episodes": 0.0}
    keys = episodes[0].keys()
    out = {key: float(np.mean([e[key] for e in episodes])) for key in keys}
    out["max_cost_overall"] = float(max(e["max_cost"] for e in episodes))
    out["n_episodes"] = float(len(episodes))
    return out
