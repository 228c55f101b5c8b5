"""Policy parts shared by both DCRL algorithms: an observation normaliser and a fused critic ensemble.

The policy is SB3's ``TD3Policy`` (actor, actor target, critic, critic target, ``predict``,
``scale_action``) with two changes:

- the features extractor normalises observations with the dataset mean and std, held as buffers,
  so a saved model predicts without its dataset;
- the critic is one batched ensemble holding the Q-networks *and* the Dataset Feasibility
  Functions F_j. They all see the same ``(s, a)`` and run as one ``baddbmm`` ensemble (docs/design.md).
  :meth:`DCRLCritic.q` and :meth:`DCRLCritic.dff` name its members; ``forward`` still returns the
  tuple of Q-values SB3's ``ContinuousCritic`` returns, and ``q1_forward`` is kept.
"""

from __future__ import annotations

import itertools
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_dcrl.common.ensemble import EnsembleLinear

#: DFF networks per tolerance level: twins, whose max is the pessimistic value (as TD3's min over Q)
DFF_TWINS = 2


class NormalizedFlattenExtractor(BaseFeaturesExtractor):
    """Flatten the observation and normalise it, ``(s - mean) / std``, with statistics stored as buffers.

    The statistics start at mean 0, std 1 and are set from the dataset by
    :meth:`DCRLPolicy.set_observation_normalization`; they are saved with the policy.

    :param observation_space: a ``Box`` space
    """

    obs_mean: th.Tensor
    obs_std: th.Tensor

    def __init__(self, observation_space: spaces.Box) -> None:
        n_features = int(np.prod(observation_space.shape))
        super().__init__(observation_space, n_features)
        self.register_buffer("obs_mean", th.zeros(n_features))
        self.register_buffer("obs_std", th.ones(n_features))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return (th.flatten(observations, start_dim=1) - self.obs_mean) / self.obs_std


class EnsembleMLP(nn.Module):
    """A batched ensemble of MLPs with scalar outputs, sharing the input ``(B, in)``.

    :param n_members: number of networks
    :param in_features: input size
    :param net_arch: hidden layer sizes
    :param activation_fn: activation between layers
    """

    def __init__(self, n_members: int, in_features: int, net_arch: list[int], activation_fn: type[nn.Module]) -> None:
        super().__init__()
        sizes = [in_features, *net_arch, 1]
        self.n_members = n_members
        self.layers = nn.ModuleList(EnsembleLinear(n_members, i, o) for i, o in itertools.pairwise(sizes))
        self.activation = activation_fn()

    def forward(self, x: th.Tensor, members: slice = slice(None)) -> th.Tensor:
        """``x`` -> ``(B, n)`` for the ``n`` members selected by the slice ``members``.

        ``x`` is ``(B, in)``, one input for every member, or ``(n, B, in)``, an input per selected
        member (one batched pass where members must see different inputs, e.g. different actions).
        Selecting members slices the stacked weights (a view): unselected members cost nothing.
        """
        n = len(range(*members.indices(self.n_members)))
        if x.dim() == 3:
            if x.shape[0] != n:
                raise ValueError(f"per-member input has {x.shape[0]} members, the selection has {n}.")
            h = x
        else:
            h = x.unsqueeze(0).expand(n, *x.shape)
        for i, layer in enumerate(self.layers):
            h = layer(h, members)
            if i < len(self.layers) - 1:
                h = self.activation(h)
        return h.squeeze(-1).transpose(0, 1)


class DCRLCritic(BaseModel):
    """Q-networks and Dataset Feasibility Functions as one fused ensemble.

    Columns of :meth:`all_values`: the ``n_critics`` Q-values first, then the ``n_feasibility``
    DFF values ``F_j(s, a)`` (``F > 0``: a violation is expected from ``(s, a)`` on), grouped by
    tolerance level in twins (:func:`dff_level`). :meth:`values`, :meth:`q` and :meth:`dff` name them.

    :param observation_space: observation space
    :param action_space: action space
    :param net_arch: hidden layer sizes of every member
    :param features_extractor: features extractor
    :param features_dim: number of features
    :param activation_fn: activation function
    :param normalize_images: unused (Box observations only), kept for SB3's interface
    :param n_critics: number of Q-networks
    :param n_feasibility: number of DFF networks
    :param share_features_extractor: whether the features extractor is shared with the actor
    :param dff_net_arch: hidden layer sizes of the DFF networks, when they differ from ``net_arch``: the DFFs
        are then a second ensemble beside the Q-networks' (two batched passes where one served all members),
        e.g. smaller DFFs for a cheaper step (``None``: ``net_arch``, one fused ensemble)
    """

    features_extractor: BaseFeaturesExtractor
    #: the DFF networks when their sizes differ from the Q-networks' (``dff_net_arch``), else ``None``: in ``ensemble``
    dff_ensemble: EnsembleMLP | None

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        n_feasibility: int = 2,
        share_features_extractor: bool = False,
        dff_net_arch: list[int] | None = None,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        action_dim = int(np.prod(action_space.shape))
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.n_feasibility = n_feasibility
        in_features = features_dim + action_dim
        if dff_net_arch is None or list(dff_net_arch) == list(net_arch) or n_feasibility == 0:
            self.ensemble = EnsembleMLP(n_critics + n_feasibility, in_features, net_arch, activation_fn)
            self.dff_ensemble = None
        else:
            self.ensemble = EnsembleMLP(n_critics, in_features, net_arch, activation_fn)
            self.dff_ensemble = EnsembleMLP(n_feasibility, in_features, list(dff_net_arch), activation_fn)

    def all_values(self, obs: th.Tensor, actions: th.Tensor, members: slice = slice(None)) -> th.Tensor:
        """Members at ``(obs, actions)``: ``(B, n_critics + n_feasibility)``, or the columns ``members``.

        ``actions`` is ``(B, action_dim)``, or ``(n, B, action_dim)`` to give each of the ``n`` selected
        members its own actions at the same observations, in one batched pass.
        """
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        if actions.dim() == 3:
            features = features.unsqueeze(0).expand(actions.shape[0], *features.shape)
            return self._members(th.cat([features, actions], dim=2), members)
        return self._members(th.cat([features, actions], dim=1), members)

    def _members(self, x: th.Tensor, members: slice) -> th.Tensor:
        """The selected members' values at ``x`` (as :meth:`EnsembleMLP.forward`), over both ensembles when the
        DFFs have their own (``dff_net_arch``)."""
        if self.dff_ensemble is None:
            return self.ensemble(x, members)
        start, stop, step = members.indices(self.n_critics + self.n_feasibility)
        if step != 1:
            raise ValueError(f"members must be a contiguous slice, got {members}.")
        split = min(max(start, self.n_critics), stop)  # selected Q-networks: start..split, DFFs: split..stop
        n_q = split - start
        parts = []
        if n_q:
            parts.append(self.ensemble(x[:n_q] if x.dim() == 3 else x, slice(start, split)))
        if stop > split:
            dff_members = slice(split - self.n_critics, stop - self.n_critics)
            parts.append(self.dff_ensemble(x[n_q:] if x.dim() == 3 else x, dff_members))
        return parts[0] if len(parts) == 1 else th.cat(parts, dim=1)

    def values(self, obs: th.Tensor, actions: th.Tensor, dff_actions: th.Tensor | None = None) -> EnsembleValues:
        """Every member in one batched pass: the Q-networks at ``(obs, actions)``, the DFFs at
        ``(obs, dff_actions)`` (``None`` or the same tensor: at ``actions`` too)."""
        if dff_actions is None or dff_actions is actions:
            values = self.all_values(obs, actions)
        else:
            per_member = [actions] * self.n_critics + [dff_actions] * self.n_feasibility
            values = self.all_values(obs, th.stack(per_member))
        return EnsembleValues(values[:, : self.n_critics], values[:, self.n_critics :])

    def q(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The Q-values: ``(B, n_critics)``."""
        return self.all_values(obs, actions, slice(0, self.n_critics))

    def dff(self, obs: th.Tensor, actions: th.Tensor, level: int | None = None) -> th.Tensor:
        """The DFF values ``F_j(s, a)``: all of them, ``(B, n_feasibility)``, or the twins of ``level`` (:func:`dff_level`)."""
        return dff_level(self.all_values(obs, actions, slice(self.n_critics, None)), level)

    def q1_and_dff(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """What an actor loss reads: ``Q1 (B,)`` and the DFF values ``(B, n_feasibility)``; Q2 .. Qn are
        not run (one pass when Q1 is the only Q-network, as the members are then contiguous)."""
        if self.n_critics == 1:
            values = self.all_values(obs, actions)
            return values[:, 0], values[:, 1:]
        return self.q1_forward(obs, actions)[:, 0], self.dff(obs, actions)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """The Q-values, as SB3's ``ContinuousCritic`` returns them: a tuple of ``(B, 1)`` tensors."""
        values = self.all_values(obs, actions)
        return tuple(values[:, i : i + 1] for i in range(self.n_critics))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q1 only, ``(B, 1)``."""
        return self.all_values(obs, actions, slice(0, 1))


class EnsembleValues(NamedTuple):
    """Values of the critic ensemble's members at a batch of pairs, by role."""

    #: the Q-values, ``(B, n_critics)``
    q: th.Tensor
    #: the DFF values ``F_j``, ``(B, n_feasibility)``
    dff: th.Tensor


def dff_level(dff: th.Tensor, level: int | None) -> th.Tensor:
    """The twin DFFs of tolerance ``level`` among DFF values ``(B, n_feasibility)``: columns
    ``2 (level - 1) .. 2 level`` (DCRL_DFI: level 1 is epsilon1, level 2 epsilon2); ``None``: all of them."""
    if level is None:
        return dff
    n_levels = dff.shape[1] // DFF_TWINS
    if level not in range(1, n_levels + 1):
        raise ValueError(f"level must be in 1..{n_levels} (one per tolerance), got {level!r}.")
    return dff[:, DFF_TWINS * (level - 1) : DFF_TWINS * level]


#: The Q-networks' and actor's hidden layers when ``net_arch`` is left out: TD3+BC's and PRDC's 256 x 256 (SB3's TD3
#: default is 400 x 300).
DEFAULT_NET_ARCH = [256, 256]


def dff_layer_sizes(
    dff_net_arch: list[int] | float | None, net_arch: list[int] | dict[str, list[int]] | None
) -> list[int] | None:
    """The DFF networks' hidden layer sizes that ``dff_net_arch`` stands for beside a policy's ``net_arch`` (``None``
    for :data:`DEFAULT_NET_ARCH`, a ``{"pi", "qf"}`` dictionary for the critic's ``qf``): a list as given, a number as
    the critic's widths scaled by it (rounded, at least 1), ``None`` as ``None`` (the critic's own sizes)."""
    if dff_net_arch is None:
        return None
    if isinstance(dff_net_arch, bool) or not isinstance(dff_net_arch, (int, float, list, tuple)):
        raise TypeError(f"dff_net_arch must be a list of layer sizes, a width ratio or None, got {dff_net_arch!r}.")
    if not isinstance(dff_net_arch, (int, float)):
        return [int(size) for size in dff_net_arch]
    if not dff_net_arch > 0:
        raise ValueError(f"A dff_net_arch width ratio must be positive, got {dff_net_arch}.")
    critic = DEFAULT_NET_ARCH if net_arch is None else net_arch["qf"] if isinstance(net_arch, dict) else net_arch
    return [max(1, round(width * dff_net_arch)) for width in critic]


class DCRLPolicy(TD3Policy):
    """SB3's ``TD3Policy`` with a normalising features extractor and the fused :class:`DCRLCritic`.

    Takes every argument of ``TD3Policy``, plus:

    :param n_feasibility: number of DFF networks in the critic ensemble (2 for DCRL_DFG, 4 for DCRL_DFI)
    :param dff_net_arch: hidden layer sizes of the DFF networks (see :class:`DCRLCritic`), or a number: the
        critic's widths scaled by it (``0.5``: half as wide, at least one unit; DCRL_DFG's default). ``None``: the
        critic's sizes
    """

    critic: DCRLCritic  # type: ignore[assignment]
    critic_target: DCRLCritic  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = NormalizedFlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        n_feasibility: int = 2,
        dff_net_arch: list[int] | float | None = None,
    ) -> None:
        self.n_feasibility = n_feasibility
        # What the caller gave is what is saved (a ratio stays a ratio); the sizes it stands for go to the critic.
        self.dff_sizes = dff_layer_sizes(dff_net_arch, net_arch)
        self.dff_net_arch: list[int] | float | None = (
            float(dff_net_arch) if isinstance(dff_net_arch, (int, float)) else self.dff_sizes
        )
        # What the user passed is what is saved; the fused Adam default is decided here, per torch build.
        self._user_optimizer_kwargs = optimizer_kwargs
        if optimizer_kwargs is None and optimizer_class in (th.optim.Adam, th.optim.AdamW) and _fused_adam_on_cpu():
            # One kernel for all parameters: much faster than the per-tensor loop on the critic ensemble.
            optimizer_kwargs = {"fused": True}
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=list(DEFAULT_NET_ARCH) if net_arch is None else net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> DCRLCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return DCRLCritic(**critic_kwargs, n_feasibility=self.n_feasibility, dff_net_arch=self.dff_sizes).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["n_feasibility"] = self.n_feasibility
        if self.dff_net_arch is not None:  # absent from models saved before it existed, which load as fused
            data["dff_net_arch"] = self.dff_net_arch
        # Not the fused default: a model saved here must load on a torch build without fused CPU Adam.
        data["optimizer_kwargs"] = self._user_optimizer_kwargs
        return data

    def set_observation_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Set the observation statistics of every :class:`NormalizedFlattenExtractor` of the policy."""
        mean_t = th.as_tensor(np.asarray(mean, dtype=np.float32).reshape(-1), device=self.device)
        std_t = th.as_tensor(np.asarray(std, dtype=np.float32).reshape(-1), device=self.device)
        for module in self.modules():
            if isinstance(module, NormalizedFlattenExtractor):
                module.obs_mean.copy_(mean_t)
                module.obs_std.copy_(std_t)

    def obs_as_tensor(self, observation: PyTorchObs | np.ndarray) -> th.Tensor:
        """A ``(n, obs_dim)`` float tensor on the policy's device from an array of observations."""
        obs = th.as_tensor(np.asarray(observation, dtype=np.float32), device=self.device)
        return obs.reshape(-1, *self.observation_space.shape)  # type: ignore[misc]


def _fused_adam_on_cpu() -> bool:
    """Whether this torch build has the fused Adam kernel for CPU tensors (torch >= 2.4)."""
    try:
        from torch.utils._foreach_utils import _get_fused_kernels_supported_devices
    except ImportError:  # pragma: no cover - older torch
        return False
    return "cpu" in _get_fused_kernels_supported_devices()


# SB3 looks up policies by alias on each algorithm; both algorithms use this one.
MlpPolicy = DCRLPolicy
