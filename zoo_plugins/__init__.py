"""RL-Zoo entry points for the offline DCRL algorithms (DESIGN.md §7).

rl-zoo3 has no plugin hook: its ``--algo`` choices come from ``rl_zoo3.utils.ALGOS`` when its
argument parser is built, and ``--optimize`` looks the sampler up in
``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER``. :func:`register` adds the package's algorithms
to both; ``python -m zoo_plugins.train`` (``enjoy``, ``record_video``) call it and then hand over
to rl-zoo3's own entry points, with every rl-zoo3 argument.
"""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

#: rl-zoo3 name -> name of the class exported by ``sb3_dcrl`` (registered when the class exists).
ALGO_CLASSES = {"dcrl_dfg": "DCRL_DFG", "dcrl_dfi": "DCRL_DFI"}


def register() -> dict[str, type[BaseAlgorithm]]:
    """Add the DCRL algorithms, their Optuna samplers and the package's environments to rl-zoo3.

    Idempotent. ``dcrl_dfi`` is added only once ``sb3_dcrl.DCRL_DFI`` exists.

    :return: the algorithms that were registered, by their rl-zoo3 name
    """
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS

    import sb3_dcrl  # importing it registers its gymnasium environments (ToyCarTracking-v0, ...)
    from zoo_plugins.hyperparams_opt import CONVERTERS, SAMPLERS

    algos: dict[str, type[BaseAlgorithm]] = {}
    for name, class_name in ALGO_CLASSES.items():
        algo_class = getattr(sb3_dcrl, class_name, None)
        if algo_class is not None:
            algos[name] = algo_class
    ALGOS.update(algos)
    # rl-zoo3 types these tables by the type of their first function: declare them as plain tables.
    samplers: dict[str, Any] = HYPERPARAMS_SAMPLER
    converters: dict[str, Any] = HYPERPARAMS_CONVERTER
    samplers.update({name: SAMPLERS[name] for name in algos})
    converters.update({name: CONVERTERS[name] for name in algos})
    return algos


__all__ = ["ALGO_CLASSES", "register"]
