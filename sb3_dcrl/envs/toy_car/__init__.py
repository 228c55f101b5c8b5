"""Toy car tracking (``ToyCarTracking-v0``): a planar car that follows a sine-shaped path to a goal under a lane constraint.

Modules: :mod:`~sb3_dcrl.envs.toy_car.dynamics` (the task: constants, path, dynamics, reward,
termination), :mod:`~sb3_dcrl.envs.toy_car.env` (the gym env and the batched cars),
:mod:`~sb3_dcrl.envs.toy_car.rendering`, :mod:`~sb3_dcrl.envs.toy_car.controller` (the
scripted tracker), :mod:`~sb3_dcrl.envs.toy_car.metrics` (reference returns, evaluation) and
:mod:`~sb3_dcrl.envs.toy_car.datasets` (the synthetic datasets and the CLI). Importing the
package registers the ``toycar-*`` dataset names and the termination rule. See ``docs/toy_car.md``.
"""

from sb3_dcrl.envs.toy_car.controller import scripted_action
from sb3_dcrl.envs.toy_car.datasets import (
    DEFAULT_DATASET_SIZE,
    REGISTERED_FRACTIONS,
    dataset_costs,
    dataset_name,
    dataset_statistics,
    draw_dataset_picture,
    generate_dataset,
    main,
    register_toy_car_datasets,
    statistics_table,
)
from sb3_dcrl.envs.toy_car.dynamics import (
    ENV_ID,
    MAX_EPISODE_STEPS,
    OBSERVATION_NAMES,
    ReferencePath,
    ToyCarConfig,
    _wrap,
    observation_bounds,
    observe,
    reference_path,
    sample_initial_states,
    step_dynamics,
    step_outcome,
    termination,
)
from sb3_dcrl.envs.toy_car.env import ToyCarBatch, ToyCarTrackingEnv, batch_rollout
from sb3_dcrl.envs.toy_car.metrics import evaluate_policy, normalized_score, reference_returns, reference_statistics
from sb3_dcrl.envs.toy_car.rendering import TrackRenderer

register_toy_car_datasets()

__all__ = [
    "DEFAULT_DATASET_SIZE",
    "ENV_ID",
    "MAX_EPISODE_STEPS",
    "OBSERVATION_NAMES",
    "REGISTERED_FRACTIONS",
    "ReferencePath",
    "ToyCarBatch",
    "ToyCarConfig",
    "ToyCarTrackingEnv",
    "TrackRenderer",
    "_wrap",
    "batch_rollout",
    "dataset_costs",
    "dataset_name",
    "dataset_statistics",
    "draw_dataset_picture",
    "evaluate_policy",
    "generate_dataset",
    "main",
    "normalized_score",
    "observation_bounds",
    "observe",
    "reference_path",
    "reference_returns",
    "reference_statistics",
    "register_toy_car_datasets",
    "sample_initial_states",
    "scripted_action",
    "statistics_table",
    "step_dynamics",
    "step_outcome",
    "termination",
]
