"""DCRL-DFI: Dataset Feasibility Indication (DESIGN.md §3).

Two tolerances ``epsilon1 < epsilon2`` give two DFF pairs ``F(1)`` and ``F(2)``. For a state ``s``
with ``a = pi(s)``:

- in distribution (ID), ``F(1) <= 0``: the DFG actor loss with ``F(1)``;
- slightly OOD, ``F(1) > 0 >= F(2)``: ``-Q + lambda2 * F(2)``, with the critics trained on model
  rollouts as well as real data;
- OOD, ``F(2) > 0``: ``lambda2 * F(2)`` only, which brings the policy back to the feasible zone.

A probabilistic ensemble dynamics model (:class:`~sb3_dcrl.common.dynamics.EnsembleDynamicsModel`)
is fitted on the dataset. Every ``rollout_freq`` gradient steps, branches start from dataset
states and follow the current policy (plus exploration noise) for up to ``rollout_horizon``
steps; a branch stops at the first step where ``h_eps2(s, a) > 0`` or ``F(2)(s, a) > 0``: the
``epsilon2`` zone is the budget of counterfactual steps. Model transitions go into a
:class:`~sb3_dcrl.common.buffers.ModelRolloutBuffer` with their exact distance; each gradient step
mixes real and model samples by ``real_ratio``. Both DFF pairs train on model transitions too,
since that is where ``h != -epsilon``.
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import polyak_update

from sb3_dcrl.common.buffers import ModelRolloutBuffer
from sb3_dcrl.common.constraint import DatasetConstraint
from sb3_dcrl.common.dynamics import EnsembleDynamicsModel
from sb3_dcrl.common.feasibility import dff_loss, reachability_target
from sb3_dcrl.common.offline import DatasetSpec
from sb3_dcrl.common.policies import DCRLPolicy
from sb3_dcrl.dcrl_dfg.dcrl_dfg import DCRL_DFG
from sb3_dcrl.dcrl_dfi.policies import MlpPolicy

SelfDCRL_DFI = TypeVar("SelfDCRL_DFI", bound="DCRL_DFI")

#: Region codes of :meth:`DCRL_DFI.regions`.
IN_DISTRIBUTION, SLIGHTLY_OOD, OOD = 0, 1, 2


def classify_regions(f1: th.Tensor, f2: th.Tensor) -> th.Tensor:
    """Region of each state from its DFF values at ``pi(s)``: 0 ID (``F1 <= 0``), 1 slightly OOD
    (``F1 > 0 >= F2``), 2 OOD (``F2 > 0``). ``F2`` decides first: a state beyond the wide zone is OOD."""
    regions = th.full_like(f1, SLIGHTLY_OOD, dtype=th.long)
    regions[f1 <= 0] = IN_DISTRIBUTION
    regions[f2 > 0] = OOD
    return regions


class DCRL_DFI(DCRL_DFG):
    """Dataset Feasibility Indication: DCRL_DFG with two tolerances and model rollouts.

    Takes every argument of :class:`~sb3_dcrl.DCRL_DFG` (``epsilon`` and ``epsilon_percentile``
    define ``epsilon1``; the PRDC switch ``nn_action_weight`` is DFG's ablation and is refused), plus:

    :param epsilon2: the wide tolerance; ``None`` uses ``epsilon2_scale * epsilon1``
    :param epsilon2_scale: ``epsilon2 / epsilon1`` when ``epsilon2`` is ``None`` (must be > 1)
    :param lambda2: weight of ``F(2)`` in the slightly-OOD and OOD actor losses
    :param dynamics_model: a fitted or unfitted :class:`EnsembleDynamicsModel`, a path written by its
        ``save()``, or ``None`` to build one with ``dynamics_kwargs``; an unfitted model is fitted on
        the dataset when ``learn()`` starts (the costly part: fit once, save, and reuse)
    :param dynamics_kwargs: constructor arguments of a new dynamics model (``termination`` defaults to
        the dataset's ``env_id``)
    :param dynamics_fit_kwargs: arguments of ``EnsembleDynamicsModel.fit``
    :param rollout_freq: gradient steps between two rounds of model rollouts
    :param rollout_batch_size: number of branches (dataset start states) per round
    :param rollout_horizon: maximum branch length ``H`` (1 to 5)
    :param rollout_noise: std of the Gaussian noise added to the policy's actions in rollouts
    :param rollout_retain: number of rollout rounds the model buffer keeps (its capacity is
        ``rollout_retain * rollout_batch_size * rollout_horizon``)
    :param real_ratio: fraction of real transitions in each batch, in ``[0, 1]``
    :param uncertainty_penalty: MOPO's coefficient: model rewards are ``r - c * max_m ||sigma_m||``
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    #: DCRL_DFG arguments that DCRL_DFI holds at these values (it refuses others)
    fixed_arguments: ClassVar[dict[str, Any]] = {"nn_action_weight": 0.0, "skip_dominated_next_queries": False}

    def __init__(
        self,
        policy: str | type[DCRLPolicy],
        env: GymEnv | str | None,
        dataset: DatasetSpec | None = None,
        epsilon2: float | None = None,
        epsilon2_scale: float = 2.0,
        lambda2: float = 1.0,
        dynamics_model: EnsembleDynamicsModel | str | None = None,
        dynamics_kwargs: dict[str, Any] | None = None,
        dynamics_fit_kwargs: dict[str, Any] | None = None,
        rollout_freq: int = 1000,
        rollout_batch_size: int = 5000,
        rollout_horizon: int = 3,
        rollout_noise: float = 0.1,
        rollout_retain: int = 5,
        real_ratio: float = 0.5,
        uncertainty_penalty: float = 0.0,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        # The PRDC ablation's term and the next-state shortcut are DCRL_DFG's alone (DCRL_DFI's two-level
        # DFF targets search every next-state query).
        for name, fixed in self.fixed_arguments.items():
            if kwargs.pop(name, fixed) != fixed:
                raise ValueError(f"{name} is a DCRL_DFG option; DCRL_DFI does not use it (it stays {fixed!r}).")
        if epsilon2 is not None and kwargs.get("epsilon") is not None and not kwargs["epsilon"] < epsilon2:
            raise ValueError(f"epsilon1 must be < epsilon2, got epsilon={kwargs['epsilon']} and epsilon2={epsilon2}.")
        if epsilon2 is None and not epsilon2_scale > 1.0:
            raise ValueError(f"epsilon2_scale must be > 1 (epsilon1 < epsilon2), got {epsilon2_scale}.")
        if not (isinstance(rollout_horizon, int) and 1 <= rollout_horizon <= 5):
            raise ValueError(f"rollout_horizon must be an integer in [1, 5], got {rollout_horizon!r}.")
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}.")
        for name, value in (
            ("rollout_freq", rollout_freq),
            ("rollout_batch_size", rollout_batch_size),
            ("rollout_retain", rollout_retain),
        ):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if lambda2 < 0 or uncertainty_penalty < 0 or rollout_noise < 0:
            raise ValueError("lambda2, uncertainty_penalty and rollout_noise must be >= 0.")
        self.epsilon2 = epsilon2
        self.epsilon2_scale = epsilon2_scale
        self.lambda2 = lambda2
        self.dynamics_kwargs = dict(dynamics_kwargs or {})
        self.dynamics_fit_kwargs = dict(dynamics_fit_kwargs or {})
        self.rollout_freq = rollout_freq
        self.rollout_batch_size = rollout_batch_size
        self.rollout_horizon = rollout_horizon
        self.rollout_noise = rollout_noise
        self.rollout_retain = rollout_retain
        self.real_ratio = real_ratio
        self.uncertainty_penalty = uncertainty_penalty
        self.model_buffer: ModelRolloutBuffer | None = None
        self._dynamics_arg = dynamics_model
        self.dynamics_model: EnsembleDynamicsModel | None = None
        self._dynamics_constructor: dict[str, Any] | None = None
        self._last_rollout_update = -1
        policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
        policy_kwargs.setdefault("n_feasibility", 4)
        super().__init__(
            policy,
            env,
            dataset=dataset,
            policy_kwargs=policy_kwargs,
            _init_setup_model=_init_setup_model,
            **self.fixed_arguments,
            **kwargs,
        )

    # ------------------------------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        super()._setup_model()
        if self.policy.n_feasibility != 4:
            raise ValueError(
                f"DCRL_DFI needs a critic with 4 DFF networks (n_feasibility=4), got {self.policy.n_feasibility}."
            )
        self._setup_dynamics()
        self._setup_model_buffer()

    def _setup_dynamics(self) -> None:
        if self._dynamics_constructor is not None and self._dynamics_arg is None:
            # Loading: rebuild the saved model's architecture; set_parameters() then loads its weights.
            self.dynamics_model = EnsembleDynamicsModel.from_constructor_parameters(self._dynamics_constructor, self.device)
            return
        arg = self._dynamics_arg
        self._dynamics_arg = None  # never pickled: the weights are saved as a state dict
        if isinstance(arg, EnsembleDynamicsModel):
            model = arg.to(self.device)
        elif isinstance(arg, str):
            model = EnsembleDynamicsModel.load(arg, device=self.device)
        else:
            kwargs = dict(self.dynamics_kwargs)
            if "termination" not in kwargs and self.dataset is not None:
                kwargs["termination"] = self.dataset.metadata.get("env_id")
            obs_dim, action_dim = int(np.prod(self.observation_space.shape)), int(np.prod(self.action_space.shape))  # type: ignore[union-attr,arg-type]
            model = EnsembleDynamicsModel(obs_dim, action_dim, device=self.device, **kwargs)
        self.dynamics_model = model
        self._dynamics_constructor = model.get_constructor_parameters()

    def _setup_model_buffer(self) -> None:
        self.model_buffer = ModelRolloutBuffer(
            self.rollout_retain * self.rollout_batch_size * self.rollout_horizon,
            self.observation_space,
            self.action_space,
            device=self.device,
            extra_fields={"distance": 1, "origin": 1},
        )

    def _on_dataset_attached(self, constraint: DatasetConstraint) -> None:
        super()._on_dataset_attached(constraint)
        #: the tolerances in use; saved with the model
        self.epsilon1_ = constraint.epsilon
        self.epsilon2_ = float(self.epsilon2) if self.epsilon2 is not None else self.epsilon2_scale * constraint.epsilon
        if not self.epsilon1_ < self.epsilon2_:
            raise ValueError(f"epsilon1 must be < epsilon2, got {self.epsilon1_:.4g} and {self.epsilon2_:.4g}.")
        if self.d_max is None:
            # The default clip is relative to the tolerance: make it so for the wide one as well.
            constraint.d_max = max(constraint.d_max, self.epsilon2_ + 2.0 * float(np.sqrt(constraint.action_dim)))
        elif not self.d_max > self.epsilon2_:
            raise ValueError(f"d_max ({self.d_max:.4g}) must exceed epsilon2 ({self.epsilon2_:.4g}).")

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "model_buffer", "_dynamics_arg"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return [*state_dicts, "dynamics_model"], tensors

    # ------------------------------------------------------------------------------------------ public API
    def feasibility(self, obs: np.ndarray, actions: np.ndarray, level: int = 1) -> np.ndarray:  # type: ignore[override]
        """DFF value ``max_j F(level)_j(s, a)`` of each pair: ``<= 0`` inside the ``epsilon_level`` zone."""
        columns = self._level_columns(level)
        obs_t = self._obs_tensor(obs)
        actions_t = self._scaled_action_tensor(actions, len(obs_t))
        with th.no_grad():
            values = self.policy.critic.feasibility(obs_t, actions_t)[:, columns]
        return values.max(dim=1).values.cpu().numpy()

    def state_feasibility(self, obs: np.ndarray, level: int = 1) -> np.ndarray:  # type: ignore[override]
        """State view ``C(level)(s) = max_j F(level)_j(s, pi(s))``."""
        columns = self._level_columns(level)
        obs_t = self._obs_tensor(obs)
        with th.no_grad():
            values = self.policy.critic.feasibility(obs_t, self.actor(obs_t))[:, columns]
        return values.max(dim=1).values.cpu().numpy()

    def regions(self, obs: np.ndarray) -> np.ndarray:
        """Region of each state under the current policy: 0 ID, 1 slightly OOD, 2 OOD."""
        obs_t = self._obs_tensor(obs)
        with th.no_grad():
            f = self.policy.critic.feasibility(obs_t, self.actor(obs_t))
        return classify_regions(f[:, :2].max(dim=1).values, f[:, 2:].max(dim=1).values).cpu().numpy()

    @staticmethod
    def _level_columns(level: int) -> slice:
        if level not in (1, 2):
            raise ValueError(f"level must be 1 (epsilon1) or 2 (epsilon2), got {level!r}.")
        return slice(0, 2) if level == 1 else slice(2, 4)

    def learn(
        self: SelfDCRL_DFI,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "DCRL_DFI",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDCRL_DFI:
        if self.dataset is not None and self.dynamics_model is not None and not self.dynamics_model.is_fitted:
            fit_kwargs = {"progress_bar": progress_bar, "max_epochs": 100, **self.dynamics_fit_kwargs}
            stats = self.dynamics_model.fit(self.dataset, **fit_kwargs)
            self.dynamics_stats_ = {key: stats[key] for key in ("epochs", "elite_holdout_mse", "time_s") if key in stats}
            if self.verbose >= 1:
                print(f"dynamics model fitted: {self.dynamics_stats_}")
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    # ------------------------------------------------------------------------------------------ rollouts
    def _cost(self, distance: th.Tensor, epsilon: float) -> th.Tensor:
        return self.constraint.cost_from_distance(distance, epsilon, self.cost_kind)

    def _env_actions(self, scaled_actions: th.Tensor) -> th.Tensor:
        assert isinstance(self.action_space, spaces.Box)
        low = th.as_tensor(self.action_space.low, device=self.device)
        high = th.as_tensor(self.action_space.high, device=self.device)
        return low + 0.5 * (scaled_actions + 1.0) * (high - low)

    def _rollout(self) -> None:
        """One round of model rollouts from dataset states, truncated at the first ``epsilon2`` violation."""
        assert self.replay_buffer is not None and self.model_buffer is not None and self.dynamics_model is not None
        constraint = self.constraint
        n_data = len(constraint)
        origin = self.replay_buffer.sample_indices(self.rollout_batch_size)
        obs = self.replay_buffer._tensors["observations"][origin]
        at_dataset_state = True
        lengths = th.zeros(self.rollout_batch_size, dtype=th.long, device=self.device)
        branch = th.arange(self.rollout_batch_size, device=self.device)
        stopped_by_zone = 0
        model_error = []
        for _ in range(self.rollout_horizon):
            with th.no_grad():
                actions = self.actor(obs)
                actions = (actions + self.rollout_noise * th.randn_like(actions)).clamp_(-1.0, 1.0)
                f2 = self.critic.feasibility(obs, actions)[:, 2:].max(dim=1).values
            query = constraint.candidate_bounds(origin, actions, obs=None if at_dataset_state else obs)
            distance = th.as_tensor(constraint.refine(*query)[0], device=self.device)
            violation = (self._cost(distance, self.epsilon2_) > 0) | (f2 > 0)
            stopped_by_zone += int(violation.sum())
            keep = ~violation
            if not bool(keep.any()):
                break
            obs, actions, distance, origin, branch = obs[keep], actions[keep], distance[keep], origin[keep], branch[keep]
            next_obs, rewards, terminals, info = self.dynamics_model.step(obs, self._env_actions(actions))
            rewards = rewards - self.uncertainty_penalty * info["penalty"]
            model_error.append(float(info["disagreement"].mean()))
            self.model_buffer.add(
                obs, actions, rewards, next_obs, terminals.float(), distance=distance[:, None], origin=origin[:, None].float()
            )
            lengths[branch] += 1
            alive = ~terminals
            obs, origin, branch = next_obs[alive], (origin[alive] + 1).clamp_(max=n_data - 1), branch[alive]
            at_dataset_state = False
            if len(obs) == 0:
                break
        self._record("rollout/mean_length", lengths.float().mean().item())
        self._record("rollout/stopped_by_zone", stopped_by_zone / self.rollout_batch_size)
        self._record("rollout/buffer_size", self.model_buffer.size())
        if model_error:
            self._record("rollout/model_disagreement", float(np.mean(model_error)))

    # ------------------------------------------------------------------------------------------ training
    def _train_step(self, batch_size: int) -> None:
        assert self.model_buffer is not None
        if self._last_rollout_update < 0 or self._n_updates - self._last_rollout_update >= self.rollout_freq:
            self._rollout()
            self._last_rollout_update = self._n_updates
        n_model = 0 if self.model_buffer.size() == 0 else round(batch_size * (1.0 - self.real_ratio))
        n_real = batch_size - n_model
        n_q = self.critic.n_critics

        parts: list[dict[str, th.Tensor]] = []
        if n_real > 0:
            prepared, d_policy, _, d_next = self._next_batch(n_real)
            real = prepared.batch
            parts.append(
                {
                    "obs": real.observations,
                    "actions": real.actions,
                    "rewards": real.rewards,
                    "next_obs": real.next_observations,
                    "dones": real.dones,
                    "d_data": th.zeros_like(real.rewards),  # a dataset pair is a dataset key
                    "d_next": d_next[:, None],
                    "policy_actions": prepared.policy_actions,
                    "d_policy": d_policy[:, None],
                    "next_actions": prepared.next_actions,
                    "dff_next_actions": prepared.dff_next_actions,
                }
            )
        if n_model > 0:
            parts.append(self._model_batch(n_model))
        batch = {key: th.cat([part[key] for part in parts]) for key in parts[0]}
        obs, actions, rewards, next_obs, dones = (batch[k] for k in ("obs", "actions", "rewards", "next_obs", "dones"))
        d_data, d_next, d_policy = batch["d_data"], batch["d_next"], batch["d_policy"]
        policy_actions, next_actions = batch["policy_actions"], batch["next_actions"]
        # The concatenation makes new tensors: decide from the flag, not by identity.
        dff_next = next_actions if self.dff_target_noise else batch["dff_next_actions"]

        with th.no_grad():
            target_values = self._target_values(next_obs, next_actions, dff_next)
            next_f = target_values[:, n_q:]
            next_q = target_values[:, :n_q].min(dim=1, keepdim=True).values
            target_q = rewards + (1.0 - dones) * self.gamma * next_q
            targets, policy_costs = [], []
            for level, eps in ((0, self.epsilon1_), (1, self.epsilon2_)):
                cost, next_cost = self._cost(d_data, eps), self._cost(d_next, eps)
                cols = slice(2 * level, 2 * level + 2)
                targets.append(reachability_target(cost, next_cost, next_f[:, cols], dones, self.dff_gamma))
                policy_costs.append(self._cost(d_policy, eps))

        data_values = self.critic.all_values(obs, actions)
        policy_f = self.critic.all_values(obs, policy_actions, slice(n_q, None))
        q_values = data_values[:, :n_q]
        critic_loss = F.mse_loss(q_values, target_q.expand_as(q_values)) * n_q
        f_losses = [
            dff_loss(data_values[:, n_q + 2 * lv : n_q + 2 * lv + 2], targets[lv], policy_f[:, 2 * lv : 2 * lv + 2],
                     policy_costs[lv], self.dff_lower_bound_coef)[0]
            for lv in (0, 1)
        ]  # fmt: skip
        self.critic.optimizer.zero_grad()
        (critic_loss + f_losses[0] + f_losses[1]).backward()
        self.critic.optimizer.step()

        self._record("train/critic_loss", critic_loss.item())
        self._record("train/dff1_loss", f_losses[0].item())
        self._record("train/dff2_loss", f_losses[1].item())
        self._record("train/mean_distance", d_policy.mean().item())
        self._record("train/ood_rate", (policy_costs[0] > 0).float().mean().item())
        self._record("train/ood2_rate", (policy_costs[1] > 0).float().mean().item())
        self._record("train/model_fraction", n_model / batch_size)

        if self._n_updates % self.policy_delay == 0:
            self._dfi_actor_step(obs)
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)

    def _model_batch(self, n_model: int) -> dict[str, th.Tensor]:
        """Model transitions with their exact distances (candidates around each branch's dataset index)."""
        assert self.model_buffer is not None
        constraint = self.constraint
        model, extras = self.model_buffer.sample_with_extras(n_model)
        origin = extras["origin"][:, 0].long()
        policy_actions, next_actions, dff_next = self._policy_and_target_actions(model.observations, model.next_observations)
        d_policy = constraint.refine(*constraint.candidate_bounds(origin, policy_actions, obs=model.observations))[0]
        next_origin = (origin + 1).clamp_(max=len(constraint) - 1)
        d_next = constraint.refine(*constraint.candidate_bounds(next_origin, dff_next, obs=model.next_observations))[0]
        return {
            "obs": model.observations,
            "actions": model.actions,
            "rewards": model.rewards,
            "next_obs": model.next_observations,
            "dones": model.dones,
            "d_data": extras["distance"],
            "d_next": th.as_tensor(d_next, device=self.device)[:, None],
            "policy_actions": policy_actions,
            "d_policy": th.as_tensor(d_policy, device=self.device)[:, None],
            "next_actions": next_actions,
            "dff_next_actions": dff_next,
        }

    def _dfi_actor_step(self, obs: th.Tensor) -> None:
        """Region-wise actor loss on the mixed (real + model) batch states."""
        n_q = self.critic.n_critics
        actions = self.actor(obs)
        q1 = self.critic.all_values(obs, actions, slice(0, 1))[:, 0]
        f = self.critic.all_values(obs, actions, slice(n_q, None))
        f1, f2 = f[:, :2].max(dim=1).values, f[:, 2:].max(dim=1).values
        regions = classify_regions(f1.detach(), f2.detach())
        q_term = -(self.alpha / q1.abs().mean().detach().clamp(min=1e-6)) * q1
        per_state = th.where(
            regions == IN_DISTRIBUTION,
            q_term + self.lambda_ * f1,
            th.where(regions == SLIGHTLY_OOD, q_term + self.lambda2 * f2, self.lambda2 * f2),
        )
        actor_loss = per_state.mean()
        self.actor.optimizer.zero_grad()
        actor_loss.backward(inputs=list(self.actor.parameters()))  # the critic's gradients would be discarded
        self.actor.optimizer.step()
        id_mask = regions == IN_DISTRIBUTION
        if self.lambda_lr > 0.0 and bool(id_mask.any()):
            self.lambda_ = float(np.clip(self.lambda_ + self.lambda_lr * f1[id_mask].mean().item(), 0.0, self.lambda_max))
        self._record("train/actor_loss", actor_loss.item())
        self._record("train/lambda", self.lambda_)
        self._record("train/region_id", id_mask.float().mean().item())
        self._record("train/region_slightly_ood", (regions == SLIGHTLY_OOD).float().mean().item())
        self._record("train/region_ood", (regions == OOD).float().mean().item())
