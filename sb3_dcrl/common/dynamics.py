"""Probabilistic ensemble dynamics model for DCRL-DFI (docs/design.md).

The model follows PETS / MBPO / MOPO (Chua et al. 2018, Janner et al. 2019, Yu et al. 2020):
an ensemble of ``n_members`` MLPs, each predicting a diagonal Gaussian over the targets
``y = [s' - s, r]`` from the standardised input ``x = [s, a]``. The members are trained on
bootstrap resamples of the data with the Gaussian negative log-likelihood

    L = Σ_m [ mean((μ_m - y)² · exp(-log σ²_m)) + mean(log σ²_m) ]
        + Σ_l w_l · ½‖W_l‖² + 0.01 · (Σ max_logvar - Σ min_logvar),

where the predicted log-variance is soft-clamped into learned bounds
``[min_logvar, max_logvar]`` (the last term keeps the bounds tight), and ``w_l`` is MBPO's
per-layer weight decay. A hold-out split gives each member's MSE after every epoch: a member's
best weights are kept when its hold-out MSE improves by more than ``improvement_threshold``
(relative), training stops after ``max_epochs_since_update`` epochs without any improvement,
the best weights are restored and the ``n_elites`` members with the lowest hold-out MSE become
the elites that :meth:`EnsembleDynamicsModel.step` samples from.

All members run in one call (:class:`~sb3_dcrl.common.ensemble.EnsembleLinear`). :meth:`EnsembleDynamicsModel.fit`
runs in named steps: check the arguments, split and standardise, train an epoch, keep the best members.
"""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device
from torch import nn
from tqdm.auto import tqdm

from sb3_dcrl.common.ensemble import EnsembleLinear
from sb3_dcrl.common.termination import (
    TerminationFn,
    never_terminate,
    register_termination_fn,
    registered_termination_fns,
    termination_fn,
)
from sb3_dcrl.datasets.offline import OfflineDataset

__all__ = [
    "EnsembleDynamicsModel",
    "EnsembleLinear",
    "register_termination_fn",
    "registered_termination_fns",
    "termination_fn",
]

#: MBPO's weight decays for 4 hidden layers and the output layer.
MBPO_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
#: Floor of the input standard deviation, so constant input dimensions do not divide by zero.
STD_FLOOR = 1e-3
#: Rows per forward chunk in :meth:`EnsembleDynamicsModel.step` and the hold-out evaluation,
#: which bounds the activation memory (n_members x chunk x 200 floats per layer).
PREDICT_CHUNK = 8192


def _mbpo_init_std(fan_in: int) -> float:
    """MBPO's initialisation of a layer's weights: a truncated normal with std ``1 / (2 sqrt(fan_in))``."""
    return 1.0 / (2.0 * math.sqrt(fan_in))


def _holdout_size(n: int, holdout_ratio: float, max_holdout: int) -> int:
    """Size of the hold-out split of ``n`` transitions: ``holdout_ratio`` of them, at least 1, at most ``max_holdout``."""
    return max(1, min(int(n * holdout_ratio), max_holdout))


def soft_clamp(x: th.Tensor, low: th.Tensor, high: th.Tensor) -> th.Tensor:
    """Clamp ``x`` into ``[low, high]`` with softplus, so the gradient reaches the bounds."""
    x = high - F.softplus(high - x)
    return low + F.softplus(x - low)


class _BestMembers:
    """Each member's best hold-out MSE and weights during :meth:`EnsembleDynamicsModel.fit` (early stopping).

    :param parameters: the members' parameters (leading member dimension), by name
    :param n_members: ensemble size
    :param improvement_threshold: relative decrease of a member's MSE that counts as improvement
    :param device: device of the MSE vector
    """

    def __init__(
        self, parameters: list[tuple[str, nn.Parameter]], n_members: int, improvement_threshold: float, device: th.device
    ) -> None:
        self.mse = th.full((n_members,), float("inf"), device=device)
        self.state = {name: p.detach().clone() for name, p in parameters}
        self.improvement_threshold = improvement_threshold
        self.epochs_since_update = 0

    def update(self, mse: th.Tensor, parameters: list[tuple[str, nn.Parameter]]) -> None:
        """Keep the weights of the members whose hold-out MSE improved, count the epochs without any."""
        improved = th.isinf(self.mse) | ((self.mse - mse) / self.mse > self.improvement_threshold)
        if not improved.any():
            self.epochs_since_update += 1
            return
        self.mse = th.where(improved, mse, self.mse)
        for name, p in parameters:
            self.state[name][improved] = p.detach()[improved]
        self.epochs_since_update = 0


class EnsembleDynamicsModel(nn.Module):
    """Probabilistic ensemble model of ``(s, a) -> (s', r)`` with elites, for model rollouts.

    An ``nn.Module``: its ``state_dict`` holds the weights, the log-variance bounds, the input
    standardisation, the elite indices and the hold-out errors, so an SB3 algorithm can list it
    in ``_get_torch_save_params`` (rebuilding it with the same constructor arguments on load).
    :meth:`save` / :meth:`load` store it on its own, constructor arguments included.

    :param obs_dim: state dimension
    :param action_dim: action dimension
    :param n_members: ensemble size
    :param n_elites: members used by :meth:`step` (the best by hold-out MSE)
    :param hidden_sizes: hidden layer widths of each member
    :param activation_fn: activation class (``nn.SiLU`` is MBPO's swish)
    :param weight_decays: L2 coefficient per layer (hidden layers, then the output layer). Default:
        MBPO's ``(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)`` for 4 hidden layers, otherwise evenly
        spaced from 2.5e-5 to 1e-4.
    :param learning_rate: Adam learning rate
    :param termination: termination rule of the task for :meth:`step`: a gymnasium env id (looked
        up with :func:`~sb3_dcrl.common.termination.termination_fn`), a callable
        ``fn(obs, actions, next_obs) -> bool array``, or ``None`` (never terminate)
    :param device: torch device, ``"auto"`` picks CUDA when available
    """

    # Registered buffers (declared for type checkers).
    input_mean: th.Tensor
    input_std: th.Tensor
    elite_indices: th.Tensor
    holdout_mse: th.Tensor
    fitted: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_members: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        activation_fn: type[nn.Module] = nn.SiLU,
        weight_decays: Sequence[float] | None = None,
        learning_rate: float = 1e-3,
        termination: str | TerminationFn | None = None,
        device: th.device | str = "auto",
    ) -> None:
        super().__init__()
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim), ("n_members", n_members)):
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if not isinstance(n_elites, (int, np.integer)) or not 1 <= n_elites <= n_members:
            raise ValueError(f"n_elites must be an integer in [1, n_members={n_members}], got {n_elites!r}.")
        hidden_sizes = [int(h) for h in hidden_sizes]
        if any(h < 1 for h in hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive, got {hidden_sizes}.")
        n_layers = len(hidden_sizes) + 1
        if weight_decays is None:
            weight_decays = MBPO_WEIGHT_DECAYS if n_layers == 5 else tuple(np.linspace(2.5e-5, 1e-4, n_layers))
        weight_decays = [float(w) for w in weight_decays]
        if len(weight_decays) != n_layers:
            raise ValueError(
                f"weight_decays needs one value per layer ({len(hidden_sizes)} hidden + 1 output = {n_layers}), "
                f"got {len(weight_decays)}."
            )
        if not (isinstance(activation_fn, type) and issubclass(activation_fn, nn.Module)):
            raise TypeError(f"activation_fn must be an nn.Module class, got {activation_fn!r}.")
        if learning_rate <= 0:
            raise ValueError(f"learning_rate must be positive, got {learning_rate}.")

        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.n_members = int(n_members)
        self.n_elites = int(n_elites)
        self.hidden_sizes = hidden_sizes
        self.activation_fn = activation_fn
        self.weight_decays = weight_decays
        self.learning_rate = float(learning_rate)
        self.input_dim = self.obs_dim + self.action_dim
        self.target_dim = self.obs_dim + 1  # [Δs, r]
        self.set_termination(termination)

        sizes = [self.input_dim, *hidden_sizes]
        self.hidden_layers = nn.ModuleList(
            EnsembleLinear(self.n_members, n_in, n_out, decay, init_std=_mbpo_init_std(n_in))
            for n_in, n_out, decay in zip(sizes[:-1], sizes[1:], weight_decays[:-1], strict=True)
        )
        self.activation = activation_fn()
        self.output_layer = EnsembleLinear(
            self.n_members, sizes[-1], 2 * self.target_dim, weight_decays[-1], init_std=_mbpo_init_std(sizes[-1])
        )
        # Learned log-variance bounds, initialised as in MBPO.
        self.max_logvar = nn.Parameter(th.full((1, 1, self.target_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((1, 1, self.target_dim), -10.0))

        self.register_buffer("input_mean", th.zeros(1, 1, self.input_dim))
        self.register_buffer("input_std", th.ones(1, 1, self.input_dim))
        self.register_buffer("elite_indices", th.arange(self.n_elites, dtype=th.long))
        self.register_buffer("holdout_mse", th.full((self.n_members,), float("inf")))
        self.register_buffer("fitted", th.zeros((), dtype=th.bool))

        self.to(get_device(device))
        self.optimizer = self._make_optimizer()

    def _make_optimizer(self) -> th.optim.Optimizer:
        # The fused Adam kernel is faster per step on the CPU than the foreach one; fall back where unsupported.
        try:
            return th.optim.Adam(self.parameters(), lr=self.learning_rate, fused=True)
        except (RuntimeError, ValueError, TypeError):
            return th.optim.Adam(self.parameters(), lr=self.learning_rate)

    # ------------------------------------------------------------------ properties
    @property
    def device(self) -> th.device:
        """The device of the parameters (follows ``.to()``)."""
        return self.max_logvar.device

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has run (also true after loading a fitted model)."""
        return bool(self.fitted.item())

    def set_termination(self, termination: str | TerminationFn | None) -> None:
        """Set the termination rule used by :meth:`step` (an env id, a callable or ``None``)."""
        if termination is None:
            self.termination_id: str | None = None
            self.termination_fn: TerminationFn = never_terminate
        elif isinstance(termination, str):
            self.termination_id = termination
            self.termination_fn = termination_fn(termination)
        elif callable(termination):
            self.termination_id = None
            self.termination_fn = termination
        else:
            raise TypeError(f"termination must be an env id, a callable or None, got {type(termination).__name__}.")

    # ------------------------------------------------------------------ network
    def _forward_normalized(self, x: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """Mean and soft-clamped log-variance of ``[Δs, r]`` for standardised inputs ``x``.

        :param x: ``(n, batch, input_dim)``, one slice per member (or broadcastable ``(1, batch, input_dim)``)
        :param members: indices of the members to run (all when ``None``)
        """
        n = self.n_members if members is None else len(members)
        if x.shape[0] != n:
            x = x.expand(n, -1, -1)
        for layer in self.hidden_layers:
            x = self.activation(layer(x, members))
        mean, logvar = self.output_layer(x, members).chunk(2, dim=-1)
        return mean, soft_clamp(logvar, self.min_logvar, self.max_logvar)

    def _normalize(self, inputs: th.Tensor) -> th.Tensor:
        return (inputs - self.input_mean) / self.input_std

    def forward(self, obs: th.Tensor, actions: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """Predicted Gaussian of the targets ``[s' - s, r]`` for every member.

        :param obs: ``(N, obs_dim)`` states
        :param actions: ``(N, action_dim)`` actions
        :param members: indices of the members to run (all when ``None``)
        :return: ``mean, logvar``, each ``(n_members or len(members), N, obs_dim + 1)``
        """
        x = self._normalize(th.cat([obs, actions], dim=-1).unsqueeze(0))
        return self._forward_normalized(x, members)

    def decay_loss(self) -> th.Tensor:
        """Sum of the per-layer weight-decay terms."""
        loss = self.output_layer.decay_loss()
        for layer in self.hidden_layers:
            assert isinstance(layer, EnsembleLinear)
            loss = loss + layer.decay_loss()
        return loss

    # ------------------------------------------------------------------ training
    def fit(
        self,
        dataset: OfflineDataset,
        max_epochs: int | None = None,
        batch_size: int = 256,
        holdout_ratio: float = 0.1,
        max_holdout: int = 5000,
        max_epochs_since_update: int = 5,
        improvement_threshold: float = 0.01,
        progress_bar: bool = True,
        logger: Logger | None = None,
    ) -> dict[str, Any]:
        """Train the ensemble on a dataset's transitions, with hold-out early stopping.

        The hold-out set is a random ``holdout_ratio`` of the transitions, at most
        ``max_holdout`` (MBPO caps it too: beyond a few thousand transitions the MSE estimate
        does not improve, and evaluating it every epoch costs time). The input mean/std come
        from the training part. Each member trains on its own bootstrap resample (drawn once,
        reshuffled every epoch). Randomness comes from torch's global generator, so
        ``stable_baselines3.common.utils.set_random_seed`` makes a fit reproducible.

        :param dataset: the transitions; all of them are used, terminal and time-out ones included
        :param max_epochs: hard cap on epochs (``None``: until early stopping)
        :param batch_size: minibatch size per member
        :param holdout_ratio: fraction of the data held out, in ``(0, 1)``
        :param max_holdout: cap on the hold-out size
        :param max_epochs_since_update: early-stopping patience: epochs without any member improving
        :param improvement_threshold: relative decrease of a member's hold-out MSE that counts as improvement
        :param progress_bar: show a tqdm progress bar over epochs
        :param logger: optional SB3 logger; ``dynamics/*`` values are recorded and dumped per epoch
        :return: training statistics: ``epochs``, ``stopped_early``, ``holdout_mse`` (best per
            member), ``elite_indices``, ``elite_holdout_mse`` (mean over elites), ``train_loss``
            (last epoch), ``train_size``, ``holdout_size``, ``time_s`` and ``time_per_epoch_s``
            (wall clock), ``cpu_time_s`` and ``cpu_time_per_epoch_s`` (process CPU time, all
            threads: on a shared machine it measures the work, not the queueing) and
            ``history`` (per-epoch ``train_loss`` and mean ``holdout_mse`` of all members)
        """
        self._check_fit_arguments(
            dataset, max_epochs, batch_size, holdout_ratio, max_holdout, max_epochs_since_update, improvement_threshold
        )
        train_x, train_y, holdout_x, holdout_y = self._split_and_standardize(dataset, holdout_ratio, max_holdout)
        train_size = len(train_x)
        # Bootstrap resample per member, reshuffled every epoch (MBPO).
        bootstrap = th.randint(train_size, (self.n_members, train_size)).to(self.device)
        best = _BestMembers(self._member_parameters(), self.n_members, improvement_threshold, self.device)
        history: dict[str, list[float]] = {"train_loss": [], "holdout_mse": []}
        epoch, train_loss = 0, float("nan")
        start, cpu_start = time.perf_counter(), time.process_time()
        with tqdm(total=max_epochs, desc="Fitting dynamics", unit="epoch", disable=not progress_bar) as pbar:
            while max_epochs is None or epoch < max_epochs:
                bootstrap, train_loss = self._train_epoch(train_x, train_y, bootstrap, batch_size)
                epoch += 1
                mse = self._holdout_mse(holdout_x, holdout_y)
                best.update(mse, self._member_parameters())
                history["train_loss"].append(train_loss)
                history["holdout_mse"].append(float(mse.mean()))
                elite_mse = float(th.sort(best.mse).values[: self.n_elites].mean())
                pbar.set_postfix(loss=f"{train_loss:.3f}", elite_mse=f"{elite_mse:.4f}", since_update=best.epochs_since_update)
                pbar.update(1)
                if logger is not None:
                    logger.record("dynamics/train_loss", train_loss)
                    logger.record("dynamics/holdout_mse", float(mse.mean()))
                    logger.record("dynamics/elite_holdout_mse", elite_mse)
                    logger.dump(step=epoch)
                if best.epochs_since_update >= max_epochs_since_update:
                    break
        self._keep_best_members(best)
        elapsed, cpu_elapsed = time.perf_counter() - start, time.process_time() - cpu_start
        return {
            "epochs": epoch,
            "stopped_early": best.epochs_since_update >= max_epochs_since_update,
            "holdout_mse": best.mse.tolist(),
            "elite_indices": self.elite_indices.tolist(),
            "elite_holdout_mse": float(best.mse[self.elite_indices].mean()),
            "train_loss": train_loss,
            "train_size": train_size,
            "holdout_size": len(holdout_x),
            "time_s": elapsed,
            "time_per_epoch_s": elapsed / max(epoch, 1),
            "cpu_time_s": cpu_elapsed,
            "cpu_time_per_epoch_s": cpu_elapsed / max(epoch, 1),
            "history": history,
        }

    def _check_fit_arguments(
        self,
        dataset: OfflineDataset,
        max_epochs: int | None,
        batch_size: int,
        holdout_ratio: float,
        max_holdout: int,
        max_epochs_since_update: int,
        improvement_threshold: float,
    ) -> None:
        """Refuse a dataset of other dimensions and bad arguments of :meth:`fit`, with a message naming them."""
        if not isinstance(dataset, OfflineDataset):
            raise TypeError(f"fit() needs an OfflineDataset, got {type(dataset).__name__}.")
        if dataset.obs_dim != self.obs_dim or dataset.action_dim != self.action_dim:
            raise ValueError(
                f"Dataset dimensions (obs {dataset.obs_dim}, action {dataset.action_dim}) do not match the model "
                f"(obs_dim={self.obs_dim}, action_dim={self.action_dim})."
            )
        if not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1), got {holdout_ratio}.")
        if max_epochs is not None and max_epochs < 1:
            raise ValueError(f"max_epochs must be >= 1 or None, got {max_epochs}.")
        if batch_size < 1 or max_holdout < 1 or max_epochs_since_update < 1:
            raise ValueError(
                f"batch_size, max_holdout and max_epochs_since_update must be >= 1, "
                f"got {batch_size}, {max_holdout}, {max_epochs_since_update}."
            )
        if improvement_threshold < 0:
            raise ValueError(f"improvement_threshold must be >= 0, got {improvement_threshold}.")
        n, holdout_size = len(dataset), _holdout_size(len(dataset), holdout_ratio, max_holdout)
        if n - holdout_size < 1:
            raise ValueError(f"The dataset has {n} transitions: too few to hold out {holdout_size} and train on the rest.")

    def _split_and_standardize(
        self, dataset: OfflineDataset, holdout_ratio: float, max_holdout: int
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """A random hold-out split of the inputs ``[s, a]`` and targets ``[s' - s, r]``; the input
        standardisation is fitted on the training part. Returns ``(train_x, train_y, holdout_x, holdout_y)``."""
        n, holdout_size = len(dataset), _holdout_size(len(dataset), holdout_ratio, max_holdout)
        device = self.device
        inputs = th.as_tensor(np.concatenate([dataset.observations, dataset.actions], axis=1), device=device)
        targets = th.as_tensor(
            np.concatenate([dataset.next_observations - dataset.observations, dataset.rewards[:, None]], axis=1),
            device=device,
        )
        permutation = th.randperm(n).to(device)
        train_x, train_y = inputs[permutation[holdout_size:]], targets[permutation[holdout_size:]]
        holdout_x, holdout_y = inputs[permutation[:holdout_size]], targets[permutation[:holdout_size]]
        std, mean = th.std_mean(train_x, dim=0, correction=0)
        self.input_mean.copy_(mean.view(1, 1, -1))
        self.input_std.copy_(std.clamp_min(STD_FLOOR).view(1, 1, -1))
        train_x = self._normalize(train_x.unsqueeze(0)).squeeze(0)
        holdout_x = self._normalize(holdout_x.unsqueeze(0)).squeeze(0)
        return train_x, train_y, holdout_x, holdout_y

    def _train_epoch(
        self, train_x: th.Tensor, train_y: th.Tensor, bootstrap: th.Tensor, batch_size: int
    ) -> tuple[th.Tensor, float]:
        """One pass over each member's reshuffled bootstrap resample: ``(the reshuffled resample, mean loss)``."""
        train_size = bootstrap.shape[1]
        order = th.argsort(th.rand(self.n_members, train_size), dim=1).to(self.device)
        bootstrap = bootstrap.gather(1, order)
        losses = []
        for b in range(math.ceil(train_size / batch_size)):
            idx = bootstrap[:, b * batch_size : (b + 1) * batch_size]
            losses.append(self._train_step(train_x[idx], train_y[idx]))
        return bootstrap, float(th.stack(losses).mean())

    def _keep_best_members(self, best: _BestMembers) -> None:
        """Restore each member's best weights, store the hold-out errors and choose the elites."""
        with th.no_grad():
            for name, p in self._member_parameters():
                p.copy_(best.state[name])
        self.holdout_mse.copy_(best.mse)
        self.elite_indices.copy_(th.argsort(best.mse)[: self.n_elites])
        self.fitted.fill_(True)

    def _member_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """Parameters with a leading member dimension (the shared log-variance bounds excluded)."""
        layers = [*self.hidden_layers, self.output_layer]
        return [(f"{i}.{name}", p) for i, layer in enumerate(layers) for name, p in layer.named_parameters()]

    def _train_step(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        """One Adam step on the NLL for per-member batches ``x: (M, B, in)``, ``y: (M, B, out)``."""
        mean, logvar = self._forward_normalized(x)
        inv_var = th.exp(-logvar)
        # Mean over batch and dimensions, sum over members (as in MBPO).
        nll = ((mean - y) ** 2 * inv_var).mean(dim=(1, 2)) + logvar.mean(dim=(1, 2))
        loss = nll.sum() + self.decay_loss() + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.detach()

    @th.no_grad()
    def _holdout_mse(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        """MSE of each member's mean on ``[Δs, r]`` (mean over samples and dimensions), shape ``(n_members,)``."""
        total = th.zeros(self.n_members, device=x.device)
        for start in range(0, len(x), PREDICT_CHUNK):
            mean, _ = self._forward_normalized(x[None, start : start + PREDICT_CHUNK])
            total += ((mean - y[None, start : start + PREDICT_CHUNK]) ** 2).sum(dim=(1, 2))
        return total / (len(x) * self.target_dim)

    # ------------------------------------------------------------------ prediction
    def step(
        self, obs: np.ndarray | th.Tensor, actions: np.ndarray | th.Tensor, deterministic: bool = False
    ) -> tuple[Any, Any, Any, dict[str, Any]]:
        """Predict one transition per ``(obs, action)`` pair, like a vectorised environment step.

        Stochastic (default): each sample picks a random elite and draws from its Gaussian, as in
        MBPO/MOPO. Deterministic: the mean of the elites' predicted means.

        :param obs: ``(N, obs_dim)`` states, numpy or torch
        :param actions: ``(N, action_dim)`` actions, numpy or torch
        :param deterministic: return the elite-mean prediction instead of a sample
        :return: ``next_obs (N, obs_dim)``, ``rewards (N,)``, ``terminals (N,)`` (bool, from the
            termination rule on the predicted next state) and ``info`` with, per sample,
            ``"penalty"``: MOPO's uncertainty max_m ‖σ_m‖ over the elites (all targets),
            ``"disagreement"``: max_m ‖μ_m - mean_m μ_m‖ over the elites (next-state part), and
            ``"member"``: the elite that was sampled (-1 when deterministic). Outputs are numpy
            arrays for numpy inputs and tensors on the model's device for torch inputs.
        """
        if not self.is_fitted:
            raise RuntimeError("The dynamics model is not fitted: call fit(dataset) (or load a fitted model) first.")
        is_torch = isinstance(obs, th.Tensor)
        obs_t = self._as_batch(obs, "obs", self.obs_dim)
        act_t = self._as_batch(actions, "actions", self.action_dim)
        if len(obs_t) != len(act_t):
            raise ValueError(f"'obs' has {len(obs_t)} rows but 'actions' has {len(act_t)}.")

        n = len(obs_t)
        elites = self.elite_indices
        with th.no_grad():
            prediction = th.empty(n, self.target_dim, device=self.device)
            penalty = th.empty(n, device=self.device)
            disagreement = th.empty(n, device=self.device)
            member = th.full((n,), -1, dtype=th.long, device=self.device)
            for start in range(0, n, PREDICT_CHUNK):
                rows = slice(start, start + PREDICT_CHUNK)
                mean, logvar = self.forward(obs_t[rows], act_t[rows], members=elites)
                std = th.exp(0.5 * logvar)
                penalty[rows] = th.linalg.vector_norm(std, dim=2).amax(dim=0)
                next_mean = mean[..., : self.obs_dim]
                disagreement[rows] = th.linalg.vector_norm(next_mean - next_mean.mean(dim=0), dim=2).amax(dim=0)
                if deterministic:
                    prediction[rows] = mean.mean(dim=0)
                else:
                    chunk = mean.shape[1]
                    pick = th.randint(self.n_elites, (chunk,), device=self.device)
                    arange = th.arange(chunk, device=self.device)
                    prediction[rows] = mean[pick, arange] + std[pick, arange] * th.randn_like(mean[0])
                    member[rows] = elites[pick]
            next_obs = obs_t + prediction[:, : self.obs_dim]
            rewards = prediction[:, self.obs_dim]

        next_obs_np = next_obs.cpu().numpy()
        terminals_np = np.asarray(
            self.termination_fn(obs_t.cpu().numpy(), act_t.cpu().numpy(), next_obs_np), dtype=bool
        ).reshape(-1)
        if terminals_np.shape != (n,):
            raise ValueError(f"The termination function returned shape {terminals_np.shape}, expected ({n},).")
        info: dict[str, Any] = {"penalty": penalty, "disagreement": disagreement, "member": member}
        if is_torch:
            return next_obs, rewards, th.as_tensor(terminals_np, device=self.device), info
        return (
            next_obs_np,
            rewards.cpu().numpy(),
            terminals_np,
            {key: value.cpu().numpy() for key, value in info.items()},
        )

    def _as_batch(self, array: np.ndarray | th.Tensor, name: str, dim: int) -> th.Tensor:
        tensor = th.as_tensor(array, dtype=th.float32, device=self.device)
        if tensor.ndim != 2 or tensor.shape[1] != dim:
            raise ValueError(f"'{name}' must have shape (N, {dim}), got {tuple(tensor.shape)}.")
        return tensor

    # ------------------------------------------------------------------ persistence
    def get_constructor_parameters(self) -> dict[str, Any]:
        """The constructor arguments (the activation as ``"module:qualname"``, a callable termination as ``None``)."""
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "n_members": self.n_members,
            "n_elites": self.n_elites,
            "hidden_sizes": list(self.hidden_sizes),
            "activation_fn": f"{self.activation_fn.__module__}:{self.activation_fn.__qualname__}",
            "weight_decays": list(self.weight_decays),
            "learning_rate": self.learning_rate,
            "termination": self.termination_id,
        }

    def save(self, path: str) -> None:
        """Save the constructor arguments and the ``state_dict`` with :func:`torch.save`.

        A termination rule given as a callable is not saved: pass it again to :meth:`load`.
        """
        th.save({"constructor": self.get_constructor_parameters(), "state_dict": self.state_dict()}, path)

    @classmethod
    def load(
        cls, path: str, device: th.device | str = "auto", termination: str | TerminationFn | None = None
    ) -> EnsembleDynamicsModel:
        """Load a model written by :meth:`save`.

        :param path: file written by :meth:`save`
        :param device: device to load onto
        :param termination: termination rule replacing the saved env id (needed when the saved
            model used a callable)
        """
        data = th.load(path, map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or "constructor" not in data or "state_dict" not in data:
            raise ValueError(f"'{path}' is not a file written by EnsembleDynamicsModel.save().")
        model = cls.from_constructor_parameters(data["constructor"], device=device, termination=termination)
        model.load_state_dict(data["state_dict"])
        return model

    @classmethod
    def from_constructor_parameters(
        cls,
        parameters: dict[str, Any],
        device: th.device | str = "auto",
        termination: str | TerminationFn | None = None,
    ) -> EnsembleDynamicsModel:
        """A new, unfitted model from the output of :meth:`get_constructor_parameters`.

        This is how an algorithm rebuilds the model on load before ``load_state_dict``.

        :param parameters: the dictionary of :meth:`get_constructor_parameters`
        :param device: device of the new model
        :param termination: termination rule replacing the one in ``parameters``
        """
        kwargs = dict(parameters)
        activation: Any = kwargs.pop("activation_fn", nn.SiLU)
        if isinstance(activation, str):
            module_name, _, qualname = activation.partition(":")
            activation = importlib.import_module(module_name)
            for part in qualname.split("."):
                activation = getattr(activation, part)
        if termination is not None:
            kwargs["termination"] = termination
        return cls(**kwargs, activation_fn=activation, device=device)

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, action_dim={self.action_dim}, n_members={self.n_members}, "
            f"n_elites={self.n_elites}, termination={self.termination_id!r}"
        )
