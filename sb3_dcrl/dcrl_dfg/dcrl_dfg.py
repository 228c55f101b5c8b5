"""DCRL-DFG: Dataset Feasibility Guidance (DESIGN.md §3).

TD3-style actor-critic trained offline, plus twin Dataset Feasibility Functions ``F_1, F_2``
trained on the exact nearest-neighbour cost ``h`` of ``(beta * s, a)`` to the dataset. The actor
minimises

    L_pi = -(alpha / mean|Q1|) * Q1(s, pi(s)) + lambda * mean(max_j F_j(s, pi(s)))
           + nn_action_weight * mean(||pi(s) - a_nn||^2),

with ``lambda`` fixed or adapted by dual ascent, ``lambda <- max(0, lambda + eta * mean(max_j F_j))``.
``lambda = 0`` with ``nn_action_weight = 1`` is PRDC (Ran et al., 2023, "Policy Regularization
with Dataset Constraint for Offline Reinforcement Learning", eq. 6), the ablation.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_dcrl.common.buffers import DatasetConstraintSamples
from sb3_dcrl.common.constraint import CandidateQuery, CostKind, DatasetConstraint, SearchKind, set_kdtree_threads
from sb3_dcrl.common.feasibility import dff_loss, reachability_target
from sb3_dcrl.common.offline import DatasetSpec, OfflineAlgorithm
from sb3_dcrl.common.policies import DCRLPolicy
from sb3_dcrl.dcrl_dfg.policies import MlpPolicy

SelfDCRL_DFG = TypeVar("SelfDCRL_DFG", bound="DCRL_DFG")


class _PreparedBatch(NamedTuple):
    """A sampled batch with its actions and the pending exact-distance queries."""

    batch: DatasetConstraintSamples
    policy_actions: th.Tensor
    #: the TD3 target action at s' (with smoothing noise), for the Q target
    next_actions: th.Tensor
    #: the DFF's next action at s' (the same tensor when ``dff_target_noise``)
    dff_next_actions: th.Tensor
    distances: Future | tuple[th.Tensor, th.Tensor, th.Tensor]
    #: all target members at s' (:meth:`DCRL_DFG._target_values`), when computed with the queries
    target_values: th.Tensor | None = None


class DCRL_DFG(OfflineAlgorithm):
    """Dataset Feasibility Guidance, an offline actor-critic with a Dataset Feasibility Function.

    :param policy: the policy model (``"MlpPolicy"``)
    :param env: the environment (spaces and evaluation only; ``learn()`` never steps it)
    :param dataset: an :class:`~sb3_dcrl.datasets.OfflineDataset`, a path or a registered name
    :param learning_rate: learning rate of the actor and of the critic ensemble (Q and DFF)
    :param batch_size: minibatch size
    :param tau: Polyak coefficient of all target networks
    :param gamma: discount of the Q-networks
    :param policy_delay: the actor and the targets are updated every ``policy_delay`` steps (TD3)
    :param target_policy_noise: std of the TD3 target smoothing noise
    :param target_noise_clip: clip of the target smoothing noise
    :param alpha: weight of the normalised Q term of the actor loss (TD3+BC's alpha)
    :param beta: weight of the state part of the key ``[beta * s_hat, a]``
    :param epsilon: tolerance of the cost ``h``; ``None`` calibrates it (see ``epsilon_percentile``)
    :param epsilon_percentile: percentile of leave-one-out nearest-neighbour distances used as epsilon
    :param cost_kind: ``"value"`` (``h = min(d, d_max) - epsilon``) or ``"binary"`` (``h = 1[d > epsilon]``)
    :param d_max: clip of the distance in the value cost, > epsilon (``None``: ``epsilon + 2 * sqrt(action_dim)``)
    :param dff_gamma: discount ``gamma_F`` of the DFF's reachability target. 0.5 by default (DESIGN.md said
        0.99): close to 1, an out-of-distribution policy makes every future infeasible, F is positive even on
        the dataset's pairs and gives the actor no direction back to the data (measured on the toy car,
        ``python -m sb3_dcrl.benchmark toycar-dff-gamma``; docs/dcrl_dfg.md)
    :param dff_target_noise: use the TD3 target action, smoothing noise included, as the DFF's next
        action ``a'`` (DESIGN.md §3 as first written). Off by default: the DFF then bootstraps with the
        deterministic target policy ``pi_target(s')``, the policy that acts; the noise alone (std 0.2 per
        dimension) leaves the epsilon-ball on most datasets (epsilon = 0.16 on ``hopper-medium-v5``), which
        made every next state a violation and every dataset pair look infeasible
    :param dff_lower_bound_coef: weight ``c_lb`` of the DFF lower-bound term at the policy's actions
    :param lambda_init: DFF weight ``lambda`` of the actor loss (its start value under dual ascent)
    :param lambda_lr: dual-ascent step ``eta``; 0 keeps ``lambda`` fixed
    :param lambda_max: upper clip of ``lambda`` under dual ascent
    :param nn_action_weight: weight of PRDC's ``||pi(s) - a_nn||^2`` term (0: off)
    :param normalize_states: normalise observations with the dataset statistics (policy and keys)
    :param prefetch: compute the next batch's exact distances in a worker thread while the networks
        update (the actions used, and the target members' values at ``s'``, are those of the networks
        before the update, and the costs are exact for those actions). On by default: on the idle
        2-core project machine it made training 1.76x faster on ``hopper-medium-v5`` and 1.17x on the
        toy car task; on a machine whose cores are busy with other work it can be slower
        (docs/benchmarks.md), then pass ``False``
    :param skip_dominated_next_queries: leave out the exact search of a next-state query whose cost cannot
        change the DFF target: ``h(s', a')`` enters it only through ``max(h(s', a'), max_j F_j_target(s', a'))``,
        ``h`` grows with the distance and the candidates bound the distance by ``U``, so when
        ``h(U) <= max_j F_j_target(s', a')`` the target is that max whatever the exact distance. The
        targets of a batch are identical either way (tested). The decision needs the target members at
        ``s'`` when the queries are made, so with ``prefetch`` they come from the target networks one
        update earlier. Off by default: on 1M hopper transitions it left out 22% of the next-state
        searches and gained no time, and one toy-car run with it scored far lower (docs/benchmarks.md)
    :param candidate_neighbours: nearest dataset states kept per dataset state as candidates of the exact
        search; they certify most near-data queries without a KD-tree search (0: trajectory window only;
        ``None``: 32 for states of at most 17 dimensions, or with the full-scan search for datasets of at
        most 100,000 pairs, else 0, see :class:`DatasetConstraint`)
    :param neighbour_window: trajectory neighbours used as candidates when ``candidate_neighbours=0``
    :param search: exact search of the uncertified queries: ``"kdtree"``, ``"brute"`` (a certified full
        scan, faster for keys of many dimensions such as Go1's 59) or ``"auto"`` (see :class:`DatasetConstraint`)
    :param stats_window_size: SB3 logging window
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: extra arguments of the policy (e.g. ``net_arch``)
    :param verbose: verbosity
    :param seed: random seed
    :param device: PyTorch device
    :param _init_setup_model: build the networks on creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    _timing_logged: dict[str, float]

    def __init__(
        self,
        policy: str | type[DCRLPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSpec | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        alpha: float = 2.5,
        beta: float = 2.0,
        epsilon: float | None = None,
        epsilon_percentile: float = 90.0,
        cost_kind: CostKind = "value",
        d_max: float | None = None,
        dff_gamma: float = 0.5,
        dff_lower_bound_coef: float = 1.0,
        dff_target_noise: bool = False,
        lambda_init: float = 1.0,
        lambda_lr: float = 0.0,
        lambda_max: float = 100.0,
        nn_action_weight: float = 0.0,
        normalize_states: bool = True,
        prefetch: bool = True,
        skip_dominated_next_queries: bool = False,
        candidate_neighbours: int | None = None,
        neighbour_window: int = 2,
        search: SearchKind = "auto",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        _check_args(
            beta=beta,
            policy_delay=policy_delay,
            cost_kind=cost_kind,
            dff_gamma=dff_gamma,
            lambda_init=lambda_init,
            lambda_lr=lambda_lr,
            nn_action_weight=nn_action_weight,
            alpha=alpha,
            epsilon=epsilon,
        )
        self.policy_delay = policy_delay
        self.target_policy_noise = target_policy_noise
        self.target_noise_clip = target_noise_clip
        self.alpha = alpha
        self.beta = beta
        self.epsilon = epsilon
        self.epsilon_percentile = epsilon_percentile
        self.cost_kind: CostKind = cost_kind
        self.d_max = d_max
        self.dff_gamma = dff_gamma
        self.dff_lower_bound_coef = dff_lower_bound_coef
        self.dff_target_noise = dff_target_noise
        self.lambda_ = float(lambda_init)
        self.lambda_lr = lambda_lr
        self.lambda_max = lambda_max
        self.nn_action_weight = nn_action_weight
        self.prefetch = prefetch
        self.skip_dominated_next_queries = skip_dominated_next_queries
        self.candidate_neighbours = candidate_neighbours
        self.neighbour_window = neighbour_window
        self.search = search
        self._executor: ThreadPoolExecutor | None = None
        self._pending: _PreparedBatch | None = None
        self.reset_nn_timing()
        super().__init__(
            policy,
            env,
            dataset=dataset,
            learning_rate=learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            normalize_states=normalize_states,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )
        self.policy_kwargs.setdefault("n_feasibility", 2)
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------------------------------ setup
    def _constraint_kwargs(self) -> dict[str, Any]:
        return {
            "beta": self.beta,
            "normalize_states": self.normalize_states,
            "epsilon": self.epsilon,
            "epsilon_percentile": self.epsilon_percentile,
            "d_max": self.d_max,
            "candidate_neighbours": self.candidate_neighbours,
            "neighbour_window": self.neighbour_window,
            # getattr: models saved before the option existed load with the default
            "search": getattr(self, "search", "auto"),
        }

    def _on_dataset_attached(self, constraint: DatasetConstraint) -> None:
        #: the epsilon in use (calibrated when ``epsilon=None``); saved with the model
        self.epsilon_ = constraint.epsilon

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_executor", "_pending", "nn_timing", "_timing_logged"]

    # ------------------------------------------------------------------------------------------ public API
    def feasibility(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """DFF value ``max_j F_j(s, a)`` of each pair (actions in the env's units): ``<= 0`` means in distribution.

        Works on a loaded model without its dataset.
        """
        obs_t = self._obs_tensor(obs)
        actions_t = self._scaled_action_tensor(actions, len(obs_t))
        with th.no_grad():
            values = self.policy.critic.feasibility(obs_t, actions_t)
        return values.max(dim=1).values.cpu().numpy()

    def state_feasibility(self, obs: np.ndarray) -> np.ndarray:
        """State view ``C(s) = max_j F_j(s, pi(s))``; the feasible zone is ``{s : C(s) <= 0}``."""
        obs_t = self._obs_tensor(obs)
        with th.no_grad():
            values = self.policy.critic.feasibility(obs_t, self.actor(obs_t))
        return values.max(dim=1).values.cpu().numpy()

    def learn(
        self: SelfDCRL_DFG,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "DCRL_DFG",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDCRL_DFG:
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    # ------------------------------------------------------------------------------------------ training
    def _policy_and_target_actions(self, obs: th.Tensor, next_obs: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Without gradients: ``pi(s)``, the TD3 target action ``clip(pi_target(s') + clip(noise, -c, c), -1, 1)``
        and the DFF's next action (``pi_target(s')``, or the TD3 target action when ``dff_target_noise``)."""
        with th.no_grad():
            policy_actions = self.actor(obs)
            target_actions = self.actor_target(next_obs)
            noise = th.randn_like(target_actions).mul_(self.target_policy_noise)
            noise = noise.clamp_(-self.target_noise_clip, self.target_noise_clip)
            noisy = (target_actions + noise).clamp_(-1.0, 1.0)
            return policy_actions, noisy, noisy if self.dff_target_noise else target_actions

    def _target_values(self, next_obs: th.Tensor, next_actions: th.Tensor, dff_next_actions: th.Tensor) -> th.Tensor:
        """All target members at ``s'``: the Q targets at the TD3 target action, the DFF targets
        ``F_j_target(s', a')`` at the DFF's next action, in one batched pass, ``(B, n_critics + n_feasibility)``."""
        critic = self.critic_target
        with th.no_grad():
            if dff_next_actions is next_actions:
                return critic.all_values(next_obs, next_actions)
            per_member = [next_actions] * critic.n_critics + [dff_next_actions] * critic.n_feasibility
            return critic.all_values(next_obs, th.stack(per_member))

    def _prepare(self, batch: DatasetConstraintSamples) -> _PreparedBatch:
        """Policy and target actions of a batch, and its exact distance queries (in a worker if prefetching)."""
        policy_actions, next_actions, dff_next = self._policy_and_target_actions(batch.observations, batch.next_observations)
        target_values = None
        if self.skip_dominated_next_queries:
            target_values = self._target_values(batch.next_observations, next_actions, dff_next)
        candidates_start = time.perf_counter()
        constraint = self.constraint
        # Candidate bounds on the training device now; the KD-tree refinement (GIL released) later.
        inside = batch.next_indices >= 0
        policy_query = constraint.candidate_bounds(batch.indices, policy_actions)
        next_query = constraint.candidate_bounds(batch.next_indices[inside], dff_next[inside])
        # Next states that are not dataset states (episode ends) need a full query, except true
        # terminations, whose next state is never bootstrapped from.
        outside = (~inside) & (batch.dones[:, 0] < 0.5)
        n_queries = int(inside.sum()) + int(outside.sum())
        next_bounds = next_query.bound  # the filtering below makes new arrays
        searched = np.ones(len(next_bounds), dtype=bool)
        if target_values is not None:
            searched, outside = self._undominated(target_values, inside, outside, next_query)
            next_query = CandidateQuery(*(part[searched] for part in next_query))
        outside_query = (batch.next_observations[outside].cpu().numpy(), dff_next[outside].cpu().numpy())
        args = (policy_query, next_query, outside_query, inside.cpu().numpy(), outside.cpu().numpy(), next_bounds, searched)
        timing = self.nn_timing
        timing["next_queries"] += n_queries
        timing["next_skipped"] += n_queries - int(searched.sum()) - int(outside.sum())
        timing["candidates"] += time.perf_counter() - candidates_start
        if self.prefetch:
            if self._executor is None:
                # OpenMP's thread count is per calling thread: set pykdtree's to 1 in the worker as well.
                self._executor = ThreadPoolExecutor(
                    max_workers=1, thread_name_prefix="dcrl-nn", initializer=set_kdtree_threads, initargs=(1,)
                )
            pending = self._executor.submit(self._distances, *args)
            return _PreparedBatch(batch, policy_actions, next_actions, dff_next, pending, target_values)
        return _PreparedBatch(batch, policy_actions, next_actions, dff_next, self._distances(*args), target_values)

    def _undominated(
        self, target_values: th.Tensor, inside: th.Tensor, outside: th.Tensor, next_query: CandidateQuery
    ) -> tuple[np.ndarray, th.Tensor]:
        """Which next-state queries can change the DFF target: ``(searched, among the in-dataset next
        states; outside, the remaining full queries)``.

        The target takes ``max(h(s', a'), max_j F_j_target(s', a'))``, and ``h`` is non-decreasing in the
        distance ``d``. A query bounded by ``d <= U`` with ``h(U) <= max_j F_j_target`` is dominated: any
        ``d`` gives the same target, and ``U`` stands in for it. A full query (no candidates) is bounded
        by ``h(d_max)``, the largest cost. The comparison uses the same float32 arithmetic as the target.
        """
        constraint = self.constraint
        f_max = target_values[:, self.critic.n_critics :].max(dim=1).values.cpu()
        bound_cost = constraint.cost_from_distance(th.as_tensor(next_query.bound), self.epsilon_, self.cost_kind)
        # Certified queries cost no search: they stay, so that the statistics count them as certified.
        searched = ~((bound_cost <= f_max[inside.cpu()]).numpy() & ~next_query.certified)
        top_cost = constraint.cost_from_distance(th.tensor(constraint.d_max, dtype=th.float32), self.epsilon_, self.cost_kind)
        outside = outside & ~(top_cost <= f_max).to(outside.device)
        return searched, outside

    def _distances(
        self,
        policy_query: CandidateQuery,
        next_query: CandidateQuery,
        outside_query: tuple[np.ndarray, np.ndarray],
        inside: np.ndarray,
        outside: np.ndarray,
        next_bounds: np.ndarray,
        searched: np.ndarray,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Exact ``d(s, pi(s))``, its nearest dataset index, and ``d(s', a')``; timed for the logs.

        ``next_bounds`` are the candidate bounds of all in-dataset next states, ``searched`` those of
        them in ``next_query``; the others are dominated and keep their bound (see :meth:`_undominated`).
        Dominated next states outside the dataset (not in ``outside``) get ``d_max``."""
        start = time.perf_counter()
        constraint = self.constraint
        # One KD-tree call for the policy's and the next states' queries (a call has a fixed cost).
        n_policy = len(policy_query[1])
        merged = CandidateQuery(*(np.concatenate([p, q]) for p, q in zip(policy_query, next_query)))
        distances, nearest_all = constraint.refine(*merged)
        d_policy, nearest = distances[:n_policy], nearest_all[:n_policy]
        d_next = np.zeros(len(inside), dtype=np.float32)
        d_inside = next_bounds.astype(np.float32)
        d_inside[searched] = distances[n_policy:]
        d_next[inside] = d_inside
        # Not bootstrapped (true terminations) or dominated: any value in [d, d_max] gives the same target.
        d_next[~inside & ~outside] = constraint.d_max
        if outside.any():
            d_next[outside] = constraint.query_scaled(*outside_query)[0]
        self.nn_timing["compute"] += time.perf_counter() - start
        return (
            th.as_tensor(d_policy, device=self.device),
            th.as_tensor(nearest, device=self.device),
            th.as_tensor(d_next, device=self.device),
        )

    def _end_training(self) -> None:
        if self._pending is not None and isinstance(self._pending.distances, Future):
            self._pending.distances.result()
        self._pending = None
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def _next_batch(self, batch_size: int) -> tuple[_PreparedBatch, th.Tensor, th.Tensor, th.Tensor]:
        assert self.replay_buffer is not None
        if self._pending is None or len(self._pending.batch.indices) != batch_size:
            self._pending = self._prepare(self.replay_buffer.sample(batch_size))
        current = self._pending
        if self.prefetch:
            # Queue the next batch's queries: they run while this step's networks update.
            self._pending = self._prepare(self.replay_buffer.sample(batch_size))
        else:
            self._pending = None
        wait_start = time.perf_counter()
        distances = current.distances.result() if isinstance(current.distances, Future) else current.distances
        self.nn_timing["wait"] += time.perf_counter() - wait_start
        return current, *distances

    def _train_step(self, batch_size: int) -> None:
        step_start = time.perf_counter()
        prepared, d_policy, nearest, d_next = self._next_batch(batch_size)
        batch = prepared.batch
        constraint = self.constraint
        n_q = self.critic.n_critics
        policy_actions = prepared.policy_actions

        with th.no_grad():
            policy_cost = constraint.cost_from_distance(d_policy[:, None], self.epsilon_, self.cost_kind)
        target_q, target_f = self._td_targets(prepared, d_next)

        # The fused ensemble on the dataset pairs (all members), and its DFF members on the policy's pairs.
        data_values = self.critic.all_values(batch.observations, batch.actions)
        policy_f = self.critic.all_values(batch.observations, policy_actions, slice(n_q, None))
        q_values = data_values[:, :n_q]
        critic_loss = F.mse_loss(q_values, target_q.expand_as(q_values)) * n_q
        f_loss, f_regression = dff_loss(data_values[:, n_q:], target_f, policy_f, policy_cost, self.dff_lower_bound_coef)
        self.critic.optimizer.zero_grad()
        (critic_loss + f_loss).backward()
        self.critic.optimizer.step()

        self._record("train/critic_loss", critic_loss.item())
        self._record("train/dff_loss", f_loss.item())
        self._record("train/dff_regression_loss", f_regression.item())
        self._record("train/mean_distance", d_policy.mean().item())
        self._record("train/ood_rate", (policy_cost > 0).float().mean().item())

        if self._n_updates % self.policy_delay == 0:
            self._actor_step(batch, constraint, nearest)
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)

        timing = self.nn_timing
        timing["step"] += time.perf_counter() - step_start
        timing["steps"] += 1
        if timing["steps"] % 100 == 0:
            # Share of the step's wall time spent waiting for, or computing, nearest neighbours over the
            # last 100 steps: "blocking" is what the training loop loses (candidates + waiting for the
            # worker), "compute" is all nearest-neighbour work, partly overlapped with the update.
            last = self._timing_logged
            step = timing["step"] - last["step"]
            blocking = timing["wait"] + timing["candidates"] - last["wait"] - last["candidates"]
            compute = timing["compute"] + timing["candidates"] - last["compute"] - last["candidates"]
            self._record("time/nn_blocking_share", blocking / step)
            self._record("time/nn_compute_share", compute / step)
            self._timing_logged = dict(timing)

    def _td_targets(self, prepared: _PreparedBatch, d_next: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The TD3 target of the Q members and the reachability target of the DFFs, ``(B, 1)`` each."""
        batch, n_q = prepared.batch, self.critic.n_critics
        constraint = self.constraint
        with th.no_grad():
            # Every dataset pair is a dataset key: d = 0, so h(s, a) = cost(0) exactly.
            cost = constraint.cost_from_distance(th.zeros_like(batch.rewards), self.epsilon_, self.cost_kind)
            next_cost = constraint.cost_from_distance(d_next[:, None], self.epsilon_, self.cost_kind)
            target_values = prepared.target_values
            if target_values is None:
                target_values = self._target_values(batch.next_observations, prepared.next_actions, prepared.dff_next_actions)
            next_q = target_values[:, :n_q].min(dim=1, keepdim=True).values
            target_q = batch.rewards + (1.0 - batch.dones) * self.gamma * next_q
            target_f = reachability_target(cost, next_cost, target_values[:, n_q:], batch.dones, self.dff_gamma)
        return target_q, target_f

    def _actor_step(self, batch: DatasetConstraintSamples, constraint: DatasetConstraint, nearest: th.Tensor) -> None:
        n_q = self.critic.n_critics
        actions = self.actor(batch.observations)
        if n_q == 1:
            values = self.critic.all_values(batch.observations, actions)
            q1, f_values = values[:, 0], values[:, 1:]
        else:
            # Q1 and the DFFs only: Q2 .. Qn take no part in the actor loss.
            q1 = self.critic.all_values(batch.observations, actions, slice(0, 1))[:, 0]
            f_values = self.critic.all_values(batch.observations, actions, slice(n_q, None))
        f_max = f_values.max(dim=1).values
        q_weight = self.alpha / q1.abs().mean().detach().clamp(min=1e-6)
        actor_loss = -q_weight * q1.mean() + self.lambda_ * f_max.mean()
        if self.nn_action_weight > 0.0:
            nn_actions = self.replay_buffer._tensors["actions"][nearest]  # type: ignore[union-attr]
            nn_term = (actions - nn_actions).pow(2).sum(dim=1).mean()
            actor_loss = actor_loss + self.nn_action_weight * nn_term
            self._record("train/nn_action_loss", nn_term.item())
        self.actor.optimizer.zero_grad()
        # Gradients for the actor only: the critic's would be thrown away (it zeroes them before its step).
        actor_loss.backward(inputs=list(self.actor.parameters()))
        self.actor.optimizer.step()
        mean_f = f_max.mean().item()
        if self.lambda_lr > 0.0:
            # Dual ascent on the constraint mean_j max F_j(s, pi(s)) <= 0.
            self.lambda_ = float(np.clip(self.lambda_ + self.lambda_lr * mean_f, 0.0, self.lambda_max))
        self._record("train/actor_loss", actor_loss.item())
        self._record("train/policy_dff", mean_f)
        self._record("train/lambda", self.lambda_)

    def reset_nn_timing(self) -> None:
        """Reset :attr:`nn_timing`: cumulative seconds of the training steps (``step``), of the candidate
        bounds (``candidates``), of the KD-tree work (``compute``, in the worker when prefetching) and of
        the loop waiting for it (``wait``), the number of ``steps``, of next-state queries (``next_queries``)
        and of those left out as dominated (``next_skipped``); the throughput benchmark reads it."""
        self.nn_timing: dict[str, float] = dict.fromkeys(
            ("step", "candidates", "compute", "wait", "steps", "next_queries", "next_skipped"), 0.0
        )
        self._timing_logged = dict(self.nn_timing)


def _check_args(**kw: Any) -> None:
    """Refuse bad hyperparameters with a message that names them."""
    if not kw["beta"] > 0:
        raise ValueError(f"beta must be > 0, got {kw['beta']}.")
    if kw["policy_delay"] < 1:
        raise ValueError(f"policy_delay must be >= 1, got {kw['policy_delay']}.")
    if kw["cost_kind"] not in ("value", "binary"):
        raise ValueError(f"cost_kind must be 'value' or 'binary', got {kw['cost_kind']!r}.")
    if not 0.0 <= kw["dff_gamma"] < 1.0:
        raise ValueError(f"dff_gamma must be in [0, 1), got {kw['dff_gamma']}.")
    for name in ("lambda_init", "lambda_lr", "nn_action_weight", "alpha"):
        if kw[name] < 0:
            raise ValueError(f"{name} must be >= 0, got {kw[name]}.")
    if kw["epsilon"] is not None and kw["epsilon"] < 0:
        raise ValueError(f"epsilon must be >= 0 or None (calibrated), got {kw['epsilon']}.")
