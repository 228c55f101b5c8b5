"""DCRL-DFG: Dataset Feasibility Guidance (docs/design.md, docs/dcrl_dfg.md).

TD3-style actor-critic trained offline, plus twin Dataset Feasibility Functions ``F_1, F_2``
trained on the exact nearest-neighbour cost ``h`` of ``(beta * s, a)`` to the dataset. The actor
minimises

    L_pi = -(alpha / mean|Q1|) * Q1(s, pi(s)) + lambda * mean(relu(max_j F_j(s, pi(s))))
           + nn_action_weight * mean(||pi(s) - a_nn||^2),

the last norm summed over the action's components, or averaged with ``nn_action_reduction="mean"`` (PRDC's
and d3rlpy's ``mse_loss``),

the DFF term hinged (``dff_hinge=True``: only violations of ``F <= 0`` count; ``False`` drops the relu), with
``lambda`` fixed or adapted by dual ascent, ``lambda <- max(0, lambda + eta * mean(max_j F_j))``.
The last term is PRDC's (Ran et al., 2023, "Policy Regularization with Dataset Constraint for Offline
Reinforcement Learning", eq. 6), on by default (``nn_action_weight = 1``): ``lambda = 0`` leaves PRDC alone,
the ablation, which differs from the default by the DFF term only (why: docs/dcrl_dfg.md).
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

from sb3_dcrl.common.actor_critic import DFFActorCritic, include_base_arguments
from sb3_dcrl.common.distances import BatchDraw, TrainingBatch
from sb3_dcrl.common.feasibility import (
    LOWER_BOUND_LADDER,
    actor_dff_term,
    dff_loss,
    distance_through_key,
    lower_bound_actions,
    lower_bound_states,
    reachability_target,
)
from sb3_dcrl.common.offline import DatasetSpec
from sb3_dcrl.common.policies import DCRLPolicy
from sb3_dcrl.dcrl_dfg.policies import MlpPolicy

SelfDCRL_DFG = TypeVar("SelfDCRL_DFG", bound="DCRL_DFG")

__all__ = ["DCRL_DFG", "LOWER_BOUND_LADDER"]


@include_base_arguments
class DCRL_DFG(DFFActorCritic):
    """Dataset Feasibility Guidance, an offline actor-critic with a Dataset Feasibility Function.

    Takes every argument of :class:`~sb3_dcrl.common.actor_critic.DFFActorCritic` (the TD3, constraint
    and DFF settings, listed there), plus the ones below. ``policy_kwargs={"n_feasibility": n}`` sets the
    number of DFF networks: 2 (twins, the default), 1 (a cheaper step, a weaker DFF: docs/dcrl_dfg.md), or 0
    (no DFF, with ``lambda_init=0`` and ``lambda_lr=0`` only: the PRDC ablation).

    :param policy: the policy model (``"MlpPolicy"``)
    :param env: the environment (spaces and evaluation only; ``learn()`` never steps it)
    :param dataset: an :class:`~sb3_dcrl.datasets.OfflineDataset`, a dictionary of arrays with D4RL's key
        names, a path or a registered name
    :param nn_action_weight: weight of PRDC's ``||pi(s) - a_nn||^2`` term, ``a_nn`` the action of the
        dataset key nearest to ``(s, pi(s))``; it pulls ``pi(s)`` toward the data inside epsilon too, where the
        DFF term does not (0: the DFF alone, the method as first written; measured: docs/dcrl_dfg.md)
    :param nn_action_reduction: how that term reduces over the action's components: ``"sum"``, the squared
        norm ``||pi(s) - a_nn||^2`` (docs/design.md), or ``"mean"``, the squared norm over the action dimension,
        as PRDC's own code and d3rlpy's take it (``mse_loss``): the same pull divided by the action dimension
    :param nn_action_gated: apply PRDC's term only at the states where the DFF says ``pi(s)`` violates the
        constraint (``max_j F_j + margin * epsilon > 0``, the pairs the hinged DFF term pulls), so that inside the
        DFF's feasible zone Q alone leads; no gradient through the gate. Needs DFF networks and
        ``nn_action_weight > 0``. Off by default (a screen's candidate: docs/dcrl_dfg.md)
    :param skip_dominated_next_queries: leave out the exact search of a next-state query whose cost cannot
        change the DFF target (the targets are the same: the networks train the same to the bit). With
        ``prefetch`` a batch drawn before a Polyak update that precedes its step (one in ``policy_delay``) has
        all its next-state queries searched, since the decision needs that step's target networks. Off by default
        (measured: docs/benchmarks.md)
    :param dff_lower_bound_noise: largest noise scale ``sigma`` of the actions where the lower bound
        ``F(s, a) >= h(s, a)`` is enforced: batch state ``i`` takes ``pi(s) + sigma_i * xi`` (clipped to the box),
        ``sigma_i`` cycling over ``sigma * (0, 1/8, 1/4, 1/2, 1)``, with its exact cost. 0 (and no state
        noise): at ``pi(s)`` only, the method as first written (the ablation table: docs/dcrl_dfg.md)
    :param dff_lower_bound_uniform: share of the batch states whose lower-bound action is drawn uniformly
        from the action box instead
    :param dff_lower_bound_state_noise: largest noise scale of the lower-bound states, in units of the state
        scale of the keys (the dataset's per-dimension std when states are normalised), on the same ladder as the
        actions, searched exactly by a full search (0: the batch's dataset states)
    :param dff_term_normalized: divide the actor's DFF term by ``mean|max_j F_j|`` (at least epsilon, no
        gradient), as TD3+BC divides its Q term by ``mean|Q|``
    :param dff_hinge: the actor's DFF term ``lambda * mean(relu(max_j F_j))``: only where the constraint ``F <= 0``
        is violated (the default since the 100k-step screen, docs/dcrl_dfg.md). False: ``lambda * mean(max_j F_j)``,
        the first wording, which also pushes a feasible ``pi(s)`` deeper into the data, down to its level
        ``-epsilon`` (models saved before the option existed train so)
    :param dff_hinge_margin: with ``dff_hinge``, hold ``pi(s)`` this far inside the DFF's feasible zone, in units
        of epsilon: the term is ``lambda * mean(relu(max_j F_j + margin * epsilon))``, in [0, 1] (0: at the
        constraint's boundary ``F = 0``; 1: at the data's own level ``-epsilon``). A DFF is least exact at that
        boundary, so a policy held on it crosses it at some states (measured: docs/dcrl_dfg.md). Needs the value
        cost (with the binary cost the data's level is the boundary)
    :param cost_action_weight: weight of the exact immediate cost ``relu(h(s, pi(s)))`` in the actor loss,
        differentiable through the nearest dataset key of the batch (0: off)
    :param lambda_dual: what dual ascent on lambda (``lambda_lr > 0``) drives to zero: ``"dff"``, the mean of
        ``max_j F_j(s, pi(s))``, or ``"ood_rate"``, the batch's out-of-distribution rate minus ``lambda_ood_target``
    :param lambda_ood_target: the target out-of-distribution rate of ``lambda_dual="ood_rate"``
    :param skip_dominated_lower_bound_queries: leave out of the search the lower-bound pairs whose cost cannot
        exceed their DFF values (every ``F_j >= h(U)``, ``U`` the candidate bound), checked again with the
        step's own DFF values, which searches the few that no longer hold: the loss is the same to the bit
        (its term is ``relu(h - F_j)^2 = 0`` there either way), and most searches far from the data go
        (docs/dcrl_dfg.md)
    :param dff_lower_bound_freq: enforce the sampled lower bound on one batch in this many (1: every batch), its
        term weighted this many times more there, so that the objective is the same on average: fewer DFF passes
        and searches per step. The default 2 scored no lower than 1 at the same AUROC and a faster step (its screen:
        docs/dcrl_dfg.md). Without sampled pairs (every lower-bound noise 0) the bound at ``pi(s)`` is on every batch
        whatever this value
    :param search_policy_every_step: search the exact ``d(s, pi(s))`` and its nearest key at every step. By default
        (``False``) they are searched for the steps that read them: the actor's (one in ``policy_delay``), and any
        whose DFF lower bound sits at ``pi(s)``; on the others only the statistics ``train/ood_rate`` and
        ``train/mean_distance`` would, which are then recorded on the searched steps only. The networks train the
        same either way (docs/benchmarks.md)
    :param prefetch_draw: with ``prefetch``, draw the next batch in the worker thread as well (the sample,
        ``pi(s)``, the target actions, the lower-bound pairs, and the target members at ``s'`` when no Polyak
        update comes between), while this step's critic runs forward and backward; the step waits for that draw
        before its first optimiser step. The networks train the same to the bit either way. Off by default: on
        the 2-core machine the gain was within its noise, and a model whose search alone keeps the worker busy
        loses (measured: docs/benchmarks.md)
    :param _init_setup_model: build the networks on creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    #: DFFs half as wide as the Q-networks (128 x 128 beside 256 x 256): a cheaper step at the same scores and AUROC
    #: (the throughput screen, docs/dcrl_dfg.md); ``policy_kwargs={"dff_net_arch": None}`` gives them the critic's sizes
    default_policy_kwargs: ClassVar[dict[str, Any]] = {"dff_net_arch": 0.5}
    # Class-level defaults: a model saved before these options existed loads and trains as it did.
    dff_lower_bound_noise = 0.0
    dff_lower_bound_uniform = 0.0
    dff_lower_bound_state_noise = 0.0
    dff_term_normalized = False
    dff_hinge = False
    dff_hinge_margin = 0.0
    cost_action_weight = 0.0
    lambda_dual = "dff"
    lambda_ood_target = 0.05
    skip_dominated_lower_bound_queries = True  # the same training either way
    dff_lower_bound_freq = 1
    nn_action_reduction = "sum"
    nn_action_gated = False
    search_policy_every_step = False  # the same training either way
    prefetch_draw = False  # the same training either way
    #: arguments a DCRL_DFG without DFF networks (``policy_kwargs`` ``n_feasibility=0``, lambda 0) never reads: it
    #: trains the same whatever their values (a stored run of the scores grid's PRDC ablation outlives their changes)
    dff_only_arguments: ClassVar[tuple[str, ...]] = (
        "dff_gamma",
        "dff_lower_bound_coef",
        "dff_target_noise",
        "dff_lower_bound_noise",
        "dff_lower_bound_uniform",
        "dff_lower_bound_state_noise",
        "dff_lower_bound_freq",
        "dff_term_normalized",
        "dff_hinge",
        "dff_hinge_margin",
        "nn_action_gated",
        "skip_dominated_next_queries",
        "skip_dominated_lower_bound_queries",
        "lambda_dual",
        "lambda_ood_target",
        "lambda_max",
    )
    #: lower-bound draws so far, whose count decides which batches carry the lower bound (dff_lower_bound_freq)
    _lower_bound_draws = 0

    def __init__(
        self,
        policy: str | type[DCRLPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSpec | None = None,
        nn_action_weight: float = 1.0,
        skip_dominated_next_queries: bool = False,
        dff_lower_bound_noise: float = 1.0,
        dff_lower_bound_uniform: float = 0.0,
        dff_lower_bound_state_noise: float = 1.0,
        dff_term_normalized: bool = False,
        cost_action_weight: float = 0.0,
        lambda_dual: str = "dff",
        lambda_ood_target: float = 0.05,
        skip_dominated_lower_bound_queries: bool = True,
        dff_lower_bound_freq: int = 2,
        dff_hinge: bool = True,
        dff_hinge_margin: float = 0.0,
        nn_action_reduction: str = "sum",
        nn_action_gated: bool = False,
        search_policy_every_step: bool = False,
        prefetch_draw: bool = False,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if nn_action_weight < 0:
            raise ValueError(f"nn_action_weight must be >= 0, got {nn_action_weight}.")
        if nn_action_reduction not in ("sum", "mean"):
            raise ValueError(f"nn_action_reduction must be 'sum' or 'mean', got {nn_action_reduction!r}.")
        if dff_lower_bound_noise < 0 or dff_lower_bound_state_noise < 0 or not 0.0 <= dff_lower_bound_uniform <= 1.0:
            raise ValueError(
                "dff_lower_bound_noise and dff_lower_bound_state_noise must be >= 0 and dff_lower_bound_uniform in "
                f"[0, 1], got {dff_lower_bound_noise}, {dff_lower_bound_state_noise} and {dff_lower_bound_uniform}."
            )
        if cost_action_weight < 0 or lambda_dual not in ("dff", "ood_rate"):
            raise ValueError(
                f"cost_action_weight must be >= 0 and lambda_dual 'dff' or 'ood_rate', got {cost_action_weight}, "
                f"{lambda_dual!r}."
            )
        if dff_lower_bound_freq < 1 or dff_lower_bound_freq != int(dff_lower_bound_freq):
            raise ValueError(f"dff_lower_bound_freq must be a whole number >= 1, got {dff_lower_bound_freq}.")
        if not 0.0 <= dff_hinge_margin <= 1.0 or (dff_hinge_margin > 0.0 and not dff_hinge):
            raise ValueError(f"dff_hinge_margin must be in [0, 1], and 0 unless dff_hinge=True, got {dff_hinge_margin}.")
        if dff_hinge_margin > 0.0 and kwargs.get("cost_kind", "value") != "value":
            raise ValueError(
                "dff_hinge_margin needs cost_kind='value': with the binary cost the data's level is the boundary."
            )
        self.nn_action_weight = nn_action_weight
        self.nn_action_reduction = nn_action_reduction
        self.nn_action_gated = nn_action_gated
        self.skip_dominated_next_queries = skip_dominated_next_queries
        self.dff_lower_bound_noise = dff_lower_bound_noise
        self.dff_lower_bound_uniform = dff_lower_bound_uniform
        self.dff_lower_bound_state_noise = dff_lower_bound_state_noise
        self.dff_term_normalized = dff_term_normalized
        self.cost_action_weight = cost_action_weight
        self.lambda_dual = lambda_dual
        self.lambda_ood_target = lambda_ood_target
        self.skip_dominated_lower_bound_queries = skip_dominated_lower_bound_queries
        self.dff_lower_bound_freq = dff_lower_bound_freq
        self.dff_hinge = dff_hinge
        self.dff_hinge_margin = dff_hinge_margin
        self.search_policy_every_step = search_policy_every_step
        self.prefetch_draw = prefetch_draw
        self._lower_bound_draws = 0
        super().__init__(policy, env, dataset=dataset, _init_setup_model=_init_setup_model, **kwargs)
        if nn_action_gated and (not self.trains_dff or nn_action_weight == 0.0):
            raise ValueError(
                "nn_action_gated needs DFF networks (policy_kwargs n_feasibility > 0) and nn_action_weight > 0, got "
                f"n_feasibility={self.policy_kwargs['n_feasibility']} and nn_action_weight={nn_action_weight}."
            )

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

    def _draw(self, batch_size: int, with_target_values: bool) -> BatchDraw:
        """The base's batch, plus the sampled lower-bound actions and states, if any (their exact distances are
        searched with the batch's), and whether its step reads ``d(s, pi(s))`` (:meth:`_reads_policy_distances`)."""
        draw = self._with_lower_bound(super()._draw(batch_size, with_target_values))
        return draw._replace(search_policy=self._reads_policy_distances(draw))

    def _splits_policy_search(self) -> bool:
        # Only the actor step reads d(s, pi(s)) and its nearest key (and a lower bound at pi(s), which asks for them
        # first): with prefetch, their search goes on in the worker while the critic updates.
        return self.prefetch

    def _draws_in_worker(self) -> bool:
        # The step itself draws no random numbers: the worker's draws take torch's in the same order.
        return self.prefetch_draw

    def _reads_policy_distances(self, draw: BatchDraw) -> bool:
        """Whether the step that ``draw`` serves reads the exact ``d(s, pi(s))`` or its nearest key: an actor step
        (PRDC's nearest action, the immediate cost, the OOD-rate dual), or one whose DFF lower bound sits at
        ``pi(s)`` (no sampled lower-bound pairs in the draw)."""
        if self.search_policy_every_step:
            return True
        assert self.batch_distances is not None
        serves = self._n_updates + self.batch_distances.steps_ahead
        return serves % self.policy_delay == 0 or self._lower_bound_at_policy()

    @property
    def _samples_lower_bound(self) -> bool:
        """Whether the lower bound ``F >= h`` is enforced at sampled pairs (noise or uniform actions, noisy states)."""
        return max(self.dff_lower_bound_noise, self.dff_lower_bound_uniform, self.dff_lower_bound_state_noise) > 0.0

    def _lower_bound_at_policy(self) -> bool:
        """Whether the batches enforce ``F >= h`` at ``pi(s)`` itself: no sampled pairs (with them, a batch that
        ``dff_lower_bound_freq`` leaves without its sampled pairs carries no lower bound at all)."""
        return self.trains_dff and self.dff_lower_bound_coef > 0.0 and not self._samples_lower_bound

    def _with_lower_bound(self, draw: BatchDraw) -> BatchDraw:
        """``draw`` with the sampled lower-bound actions and states, if this batch carries them."""
        if not self.trains_dff:
            return draw  # no DFF, no lower bound
        if not self._samples_lower_bound:
            return draw  # the lower bound at pi(s), whose distance the batch has
        self._lower_bound_draws += 1
        if (self._lower_bound_draws - 1) % self.dff_lower_bound_freq:
            return draw  # a batch without the lower bound (no extra actions: see _train_step)
        draw = draw._replace(extra_actions=self._lower_bound_actions(draw.actions.policy)[None])
        if self.dff_lower_bound_state_noise > 0.0:
            draw = draw._replace(extra_observations=self._lower_bound_states(draw.samples.observations)[None])
        if self.skip_dominated_lower_bound_queries and self.dff_lower_bound_coef > 0.0:
            assert draw.extra_actions is not None
            obs = draw.samples.observations if draw.extra_observations is None else draw.extra_observations[0]
            draw = draw._replace(extra_floor=self._dff_floor(obs, draw.extra_actions[0])[None])
        return draw

    def _lower_bound_actions(self, policy_actions: th.Tensor) -> th.Tensor:
        """``pi(s) + sigma_i * xi`` with ``sigma_i`` cycling over the noise ladder, the last rows uniform."""
        return lower_bound_actions(policy_actions, self.dff_lower_bound_noise, self.dff_lower_bound_uniform)

    def _lower_bound_states(self, observations: th.Tensor) -> th.Tensor:
        """``s + sigma_i * std * xi``, ``sigma_i`` on the ladder of :meth:`_lower_bound_actions` (same rows)."""
        return lower_bound_states(observations, self.constraint.obs_std, self.dff_lower_bound_state_noise)

    def _train_step(self, batch_size: int) -> None:
        # Sample a batch with pi(s), the TD3 target actions and their exact distances to the data
        # (searched one batch ahead in a worker when prefetching; see common/distances.py).
        assert self.batch_distances is not None
        batch = self.batch_distances.next_batch(batch_size)
        cost = self.constraint.cost_from_distance  # h(d), with the constraint's epsilon, d_max and form

        with th.no_grad():
            # Targets: TD3's clipped double-Q target, and the DFF's reachability target on h.
            next_values = batch.target_values
            if next_values is None:
                next_values = self._target_values(batch.next_observations, batch.next_actions, batch.dff_next_actions)
            next_q = next_values.q.min(dim=1, keepdim=True).values
            target_q = batch.rewards + (1.0 - batch.dones) * self.gamma * next_q
            if self._lower_bound_at_policy():
                batch = self.batch_distances.search_policy_now(batch)  # the lower bound at pi(s) reads them
            policy_cost = cost(batch.policy_distances)
            if self.trains_dff:
                target_f = reachability_target(
                    cost(batch.distances), cost(batch.next_distances), next_values.dff, batch.dones, self.dff_gamma
                )
                # The lower bound F >= h at pi(s), or at the sampled actions around it, each with its exact cost.
                bound_obs, bound_actions, bound_cost = batch.observations, batch.policy_actions, policy_cost
                if batch.extra_actions is not None and batch.extra_distances is not None:
                    bound_actions, bound_cost = batch.extra_actions[0], cost(batch.extra_distances[0])
                if batch.extra_observations is not None:
                    bound_obs = batch.extra_observations[0]
                # One batch in dff_lower_bound_freq carries the sampled bound, weighted that many times.
                bound_coef = self.dff_lower_bound_coef
                if self._samples_lower_bound:
                    bound_coef *= self.dff_lower_bound_freq if batch.extra_actions is not None else 0.0

        # Critic and DFF update: the fused ensemble at the dataset pairs, its DFFs at the lower-bound pairs.
        data_values = self.critic.values(batch.observations, batch.actions)
        critic_loss = F.mse_loss(data_values.q, target_q.expand_as(data_values.q)) * self.critic.n_critics
        loss = critic_loss
        if self.trains_dff:
            bound_f = self.critic.dff(bound_obs, bound_actions) if bound_coef > 0.0 else bound_cost  # (unused at 0)
            if batch.extra_skipped is not None and batch.extra_distances is not None:
                skipped, distances = batch.extra_skipped[0], batch.extra_distances[0]
                bound_cost = cost(self._search_undominated(skipped, bound_obs, bound_actions, bound_f, distances))
            f_loss, f_regression = dff_loss(data_values.dff, target_f, bound_f, bound_cost, bound_coef)
            loss = critic_loss + f_loss
            self._record("train/dff_loss", f_loss.item())
            self._record("train/dff_regression_loss", f_regression.item())
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.batch_distances.wait_for_draw()  # a next draw in the worker reads the networks before their update
        self.critic.optimizer.step()

        self._record("train/critic_loss", critic_loss.item())
        batch = self.batch_distances.collect_policy_search(batch)  # searched in the worker meanwhile, if split
        if batch.policy_searched:  # else candidate bounds, not distances
            self._record("train/mean_distance", batch.policy_distances.mean().item())
            # From the collected distances: the policy_cost above holds candidate bounds where the search was split.
            self._record("train/ood_rate", (cost(batch.policy_distances) > 0).float().mean().item())

        # Delayed actor update, then Polyak update of the target networks.
        if self._n_updates % self.policy_delay == 0:
            self._actor_step(batch)
            self._update_targets()
        self.batch_distances.end_step(self._record)

    def _actor_step(self, batch: TrainingBatch) -> None:
        """``-(alpha / mean|Q1|) Q1 + lambda max_j F_j`` at ``pi(s)`` (+ PRDC's term, + the immediate cost), then
        dual ascent on lambda."""
        assert self.batch_distances is not None
        batch = self.batch_distances.search_policy_now(batch)  # as it is when its draw knew it serves an actor step
        actions = self.actor(batch.observations)
        if self.trains_dff:
            q1, f_values = self.critic.q1_and_dff(batch.observations, actions)  # Q2 .. Qn take no part
            f_max = f_values.max(dim=1).values
        else:  # the PRDC ablation without DFF networks: its lambda is 0
            q1, f_max = (
                self.critic.q1_forward(batch.observations, actions)[:, 0],
                th.zeros(len(actions), device=actions.device),
            )
        q_weight = self.alpha / q1.abs().mean().detach().clamp(min=1e-6)
        # dff_term_normalized: like TD3+BC's alpha / mean|Q|, the DFF term at unit scale whatever epsilon and d_max.
        f_term = actor_dff_term(
            f_max,
            self.dff_hinge,
            self.epsilon_ if self.dff_term_normalized else None,
            margin=self.dff_hinge_margin * self.epsilon_,
        )
        actor_loss = -q_weight * q1.mean() + self.lambda_ * f_term
        if self.nn_action_weight > 0.0 or self.cost_action_weight > 0.0:
            nn_actions = self.replay_buffer._tensors["actions"][batch.nearest]  # type: ignore[union-attr]
            squared = (actions - nn_actions).pow(2)
            nn_gap = squared.mean(dim=1) if self.nn_action_reduction == "mean" else squared.sum(dim=1)
        if self.nn_action_weight > 0.0:
            if self.nn_action_gated:
                # Where the DFF flags pi(s) as out of the data, the pairs its hinged term pulls.
                gate = (f_max.detach() + self.dff_hinge_margin * self.epsilon_ > 0).to(nn_gap.dtype)
                nn_gap = nn_gap * gate
                self._record("train/nn_action_gate", gate.mean().item())
            actor_loss = actor_loss + self.nn_action_weight * nn_gap.mean()
            self._record("train/nn_action_loss", nn_gap.mean().item())
        if self.cost_action_weight > 0.0:
            distance = distance_through_key(actions, batch.policy_actions, batch.policy_distances[:, 0], nn_actions)
            immediate = th.relu(distance.clamp(max=self.constraint.d_max) - self.epsilon_).mean()
            actor_loss = actor_loss + self.cost_action_weight * immediate
            self._record("train/immediate_cost", immediate.item())
        self.actor.optimizer.zero_grad()
        # Gradients for the actor only: the critic's would be thrown away (it zeroes them before its step).
        actor_loss.backward(inputs=list(self.actor.parameters()))
        self.actor.optimizer.step()
        mean_f = f_max.mean().item()
        if self.lambda_dual == "ood_rate":
            # On the constraint: share of pi(s) out of distribution <= lambda_ood_target.
            self._dual_ascent((batch.policy_distances > self.epsilon_).float().mean().item() - self.lambda_ood_target)
        else:
            self._dual_ascent(mean_f)  # on the constraint mean_j max F_j(s, pi(s)) <= 0
        self._record("train/actor_loss", actor_loss.item())
        self._record("train/policy_dff", mean_f)
        self._record("train/lambda", self.lambda_)
