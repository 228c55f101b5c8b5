"""Export a trained policy for a robot's onboard computer: TorchScript, and ONNX where ``onnx`` is installed.

The exported module maps a batch of raw observations, in the environment's units, to the
actions that ``model.predict(obs, deterministic=True)`` returns, in the environment's units. All
the steps of ``predict`` are inside it:

1. optional ``VecNormalize`` statistics (``(obs - mean) / sqrt(var + eps)``, clipped), for
   models trained by RL-Zoo with ``normalize: true``;
2. the policy's own observation normalisation (DCRL policies hold the dataset mean and std as
   buffers of their features extractor);
3. the deterministic actor (alone: the critics and target networks are left out);
4. action scaling from the ``[-1, 1]`` squashed output to the action space's bounds (or
   clipping to them for policies without squashing), as SB3's ``predict`` does.

The onboard code needs only PyTorch (``torch.jit.load``) or an ONNX runtime, not SB3 or this package::

    from sb3_dcrl.export import export_policy
    export_policy(model, "go1_policy.pt")                     # TorchScript
    export_policy(model, "go1_policy.onnx")                   # ONNX, needs `pip install onnx`

    policy = torch.jit.load("go1_policy.pt")
    action = policy(torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1))[0].numpy()
"""

from __future__ import annotations

import copy
import importlib.util
import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

ExportFormat = Literal["torchscript", "onnx"]


class ExportedPolicy(nn.Module):
    """Raw observations ``(n, *obs_shape)`` -> actions ``(n, *action_shape)`` in the env's units.

    :param policy: an SB3 policy with a Box observation space and a Box action space
    :param vec_normalize: ``VecNormalize`` wrapper whose observation statistics the model was trained with
    """

    action_low: th.Tensor
    action_high: th.Tensor
    obs_rms_mean: th.Tensor
    obs_rms_std: th.Tensor
    clip_obs: float

    def __init__(self, policy: BasePolicy, vec_normalize: VecNormalize | None = None) -> None:
        super().__init__()
        if not isinstance(policy.observation_space, spaces.Box) or not isinstance(policy.action_space, spaces.Box):
            raise TypeError(
                f"export needs Box observation and action spaces, got {policy.observation_space} and {policy.action_space}."
            )
        self.policy = policy
        self.squash_output = bool(policy.squash_output)
        self.obs_shape = tuple(policy.observation_space.shape)
        self.action_shape = tuple(policy.action_space.shape)
        low = th.as_tensor(policy.action_space.low, dtype=th.float32)
        high = th.as_tensor(policy.action_space.high, dtype=th.float32)
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.normalize_obs = vec_normalize is not None and vec_normalize.norm_obs
        if vec_normalize is not None and self.normalize_obs:
            rms = vec_normalize.obs_rms
            if isinstance(rms, dict):
                raise TypeError("export supports VecNormalize of Box observations only, not Dict observations.")
            self.register_buffer("obs_rms_mean", th.as_tensor(rms.mean, dtype=th.float32))
            self.register_buffer("obs_rms_std", th.as_tensor(np.sqrt(rms.var + vec_normalize.epsilon), dtype=th.float32))
            self.clip_obs = float(vec_normalize.clip_obs)
        else:
            self.register_buffer("obs_rms_mean", th.zeros(self.obs_shape))
            self.register_buffer("obs_rms_std", th.ones(self.obs_shape))
            self.clip_obs = float("inf")

    def forward(self, observation: th.Tensor) -> th.Tensor:
        obs = observation.to(th.float32)
        if self.normalize_obs:
            obs = th.clamp((obs - self.obs_rms_mean) / self.obs_rms_std, -self.clip_obs, self.clip_obs)
        actions = self.policy._predict(obs, deterministic=True).reshape((-1, *self.action_shape))
        if self.squash_output:
            # SB3's BasePolicy.unscale_action: [-1, 1] -> [low, high]
            return self.action_low + 0.5 * (actions + 1.0) * (self.action_high - self.action_low)
        return th.max(th.min(actions, self.action_high), self.action_low)


#: file suffixes of each export format
SUFFIXES: dict[str, tuple[str, ...]] = {"torchscript": (".pt", ".pth"), "onnx": (".onnx",)}


def _format_of(path: Path, format: str | None) -> ExportFormat:
    """The export format of ``path``: from its suffix, checked against ``format`` when given."""
    if format is not None and format not in SUFFIXES:
        raise ValueError(f"Unknown export format '{format}': use 'torchscript' or 'onnx'.")
    suffix = path.suffix.lower()
    by_suffix = next((name for name, suffixes in SUFFIXES.items() if suffix in suffixes), None)
    if by_suffix is None:
        raise ValueError(f"Unknown export suffix '{path.suffix}' of {path}: use .pt or .pth (TorchScript) or .onnx (ONNX).")
    if format is not None and format != by_suffix:
        raise ValueError(f"{path} has a suffix of {by_suffix}, but format='{format}': use a suffix of {SUFFIXES[format]}.")
    return by_suffix  # type: ignore[return-value]


def actor_only_copy(policy: BasePolicy) -> BasePolicy:
    """A CPU copy of ``policy`` in evaluation mode, without gradients, holding only the networks that act.

    For a policy with an ``actor`` (SB3's TD3 and SAC policies, the DCRL policies) every other
    sub-module (``actor_target``, ``critic``, ``critic_target``) is dropped: ``_predict`` uses the
    actor alone. Other policies (e.g. PPO's ``ActorCriticPolicy``) are copied whole. The policy
    given is left as it is.
    """
    policy = copy.deepcopy(policy).cpu()
    policy.set_training_mode(False)
    policy.requires_grad_(False)
    if isinstance(getattr(policy, "actor", None), nn.Module):
        for name in [name for name in policy._modules if name != "actor"]:
            delattr(policy, name)
    return policy


def export_policy(
    model: BaseAlgorithm | BasePolicy,
    path: str | os.PathLike,
    format: ExportFormat | None = None,
    vec_normalize: VecNormalize | None = None,
    opset_version: int = 17,
) -> Path:
    """Write ``model``'s deterministic policy, normalisation and action scaling included, to ``path``.

    Only the networks that act are written: for SB3's actor-critic off-policy policies (TD3, SAC,
    the DCRL policies) the ``actor``, without ``actor_target``, the critics and their targets.

    :param model: a trained SB3 / sb3_dcrl model (or its policy) with Box spaces
    :param path: output file: ``.pt`` or ``.pth`` for TorchScript, ``.onnx`` for ONNX; the suffix
        selects the format when ``format`` is not given, and any other suffix is refused
    :param format: ``"torchscript"`` or ``"onnx"`` (must agree with the suffix)
    :param vec_normalize: the ``VecNormalize`` wrapper the model was trained with, if any
    :param opset_version: ONNX opset
    :return: the written path
    :raises ValueError: for an unknown format or suffix, or a suffix of the other format
    :raises ImportError: for ONNX without the ``onnx`` package
    """
    path = Path(path)
    format = _format_of(path, format)
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if not isinstance(policy, BasePolicy):
        raise TypeError(f"export_policy() needs an SB3 model or policy, got {type(model).__name__}.")
    module = ExportedPolicy(actor_only_copy(policy), vec_normalize)
    example = th.zeros((1, *module.obs_shape), dtype=th.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    with th.no_grad():
        if format == "torchscript":
            traced = th.jit.trace(module, example)
            traced.save(str(path))
        else:
            if importlib.util.find_spec("onnx") is None:
                raise ImportError("ONNX export needs the onnx package: pip install onnx")
            th.onnx.export(
                module,
                (example,),
                str(path),
                input_names=["observation"],
                output_names=["action"],
                dynamic_axes={"observation": {0: "batch"}, "action": {0: "batch"}},
                opset_version=opset_version,
                dynamo=False,
            )
    return path


def load_exported(path: str | os.PathLike) -> th.jit.ScriptModule:
    """Load a TorchScript policy written by :func:`export_policy` (on the CPU)."""
    return th.jit.load(str(path), map_location="cpu")
