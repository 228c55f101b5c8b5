"""Optuna samplers of the DCRL hyperparameters, in rl-zoo3's ``HYPERPARAMS_SAMPLER`` format.

A sampler takes ``(trial, n_actions, n_envs, additional_args)`` and returns keyword arguments of
the algorithm; rl-zoo3 updates the yml entry with them, trains for ``n_timesteps`` gradient steps
and scores the trial by the mean evaluation return of ``TrialEvalCallback`` (``--n-evaluations``
evaluations of ``--eval-episodes`` episodes; the last one is the objective). A converter turns a
finished trial's ``params`` back into keyword arguments (``--trial-id`` with ``--storage``).

Search space (DCRL_DFG):

===================== ================================ =================================================
parameter             range                            note
===================== ================================ =================================================
``learning_rate``     1e-5 .. 1e-3, log                actor and critic ensemble
``beta``              0.5 .. 8, log                    state weight of the key ``[beta * s, a]``
``epsilon_percentile`` 50 .. 99                        ``epsilon`` is calibrated (set to ``None``)
``alpha``             0.5 .. 10, log                   weight of the normalised Q term
``lambda_init``       0.1 .. 10, log                   DFF weight (start value under dual ascent)
``lambda_lr``         0, 1e-4, 1e-3, 1e-2              dual-ascent step; 0 keeps lambda fixed
===================== ================================ =================================================

DCRL_DFI uses the same ones where its constructor takes them, plus ``epsilon1_percentile``
(50 .. 90) and ``epsilon2_percentile`` (91 .. 99.5) if it calibrates its two tolerances from
percentiles (the disjoint ranges keep ``epsilon1 < epsilon2``), ``rollout_horizon`` (1 .. 5) and
``real_ratio`` (0.5 .. 0.95). Absolute tolerances (``epsilon1``, ``epsilon2``) depend on the
dataset's scale and are not sampled: they come from the yml entry.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import optuna

Sampler = Callable[[optuna.Trial, int, int, dict], dict[str, Any]]
Converter = Callable[[dict[str, Any]], dict[str, Any]]

#: Dual-ascent steps tried; 0 means a fixed lambda.
LAMBDA_LR_CHOICES = (0.0, 1e-4, 1e-3, 1e-2)


def _sample_shared(trial: optuna.Trial, accepted: set[str]) -> dict[str, Any]:
    """The hyperparameters both algorithms share, for the ones in ``accepted``."""
    space: dict[str, Callable[[], Any]] = {
        "learning_rate": lambda: trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        "beta": lambda: trial.suggest_float("beta", 0.5, 8.0, log=True),
        "alpha": lambda: trial.suggest_float("alpha", 0.5, 10.0, log=True),
        "lambda_init": lambda: trial.suggest_float("lambda_init", 0.1, 10.0, log=True),
        "lambda_lr": lambda: trial.suggest_categorical("lambda_lr", LAMBDA_LR_CHOICES),
    }
    return {name: suggest() for name, suggest in space.items() if name in accepted}


def sample_dcrl_dfg_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sample DCRL_DFG hyperparameters (see the module docstring for the ranges).

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused: no exploration noise offline)
    :param n_envs: number of environments (unused: the environment is never stepped)
    :param additional_args: rl-zoo3's extra arguments (HER settings; unused)
    :return: keyword arguments of ``DCRL_DFG``
    """
    from sb3_dcrl import DCRL_DFG

    params = _sample_shared(trial, _accepted(DCRL_DFG))
    params["epsilon_percentile"] = trial.suggest_float("epsilon_percentile", 50.0, 99.0)
    return convert_dcrl_dfg_params(params)


def convert_dcrl_dfg_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments of ``DCRL_DFG`` from sampled parameters.

    A sampled ``epsilon_percentile`` must take effect, so ``epsilon`` (which overrides it) is set to ``None``.
    """
    hyperparams = dict(sampled_params)
    if "epsilon_percentile" in hyperparams:
        hyperparams["epsilon"] = None
    return hyperparams


def sample_dcrl_dfi_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sample DCRL_DFI hyperparameters: those its constructor takes among the module docstring's list.

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused)
    :param n_envs: number of environments (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: keyword arguments of ``DCRL_DFI``
    """
    import sb3_dcrl

    accepted = _accepted(sb3_dcrl.DCRL_DFI)  # type: ignore[attr-defined]
    params = _sample_shared(trial, accepted)
    if {"epsilon1_percentile", "epsilon2_percentile"} <= accepted:
        params["epsilon1_percentile"] = trial.suggest_float("epsilon1_percentile", 50.0, 90.0)
        params["epsilon2_percentile"] = trial.suggest_float("epsilon2_percentile", 91.0, 99.5)
    if "rollout_horizon" in accepted:
        params["rollout_horizon"] = trial.suggest_int("rollout_horizon", 1, 5)
    if "real_ratio" in accepted:
        params["real_ratio"] = trial.suggest_float("real_ratio", 0.5, 0.95)
    return convert_dcrl_dfi_params(params)


def convert_dcrl_dfi_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments of ``DCRL_DFI`` from sampled parameters.

    Sampled percentiles must take effect, so the absolute tolerances they replace are set to ``None``.
    """
    hyperparams = dict(sampled_params)
    for index in (1, 2):
        if f"epsilon{index}_percentile" in hyperparams:
            hyperparams[f"epsilon{index}"] = None
    return hyperparams


def _accepted(algo_class: type) -> set[str]:
    """Names of the constructor arguments of ``algo_class``."""
    return set(inspect.signature(algo_class.__init__).parameters)


#: rl-zoo3 algorithm name -> sampler / converter (registered by :func:`zoo_plugins.register`).
SAMPLERS: dict[str, Sampler] = {"dcrl_dfg": sample_dcrl_dfg_params, "dcrl_dfi": sample_dcrl_dfi_params}
CONVERTERS: dict[str, Converter] = {"dcrl_dfg": convert_dcrl_dfg_params, "dcrl_dfi": convert_dcrl_dfi_params}
