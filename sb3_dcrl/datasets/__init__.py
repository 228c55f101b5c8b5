"""Offline datasets: the :class:`OfflineDataset` container, files, rollouts, generation, registry and scores.

Layers, each importing only those before it: ``offline`` (the container) → ``atomic``,
``loaders`` (HDF5 and ``.npz`` files), ``minari_io``, ``collect`` (rollouts) → ``registry``
(names and :func:`load_dataset`), ``scores`` → ``generate`` (D4RL recipes) → ``locomotion``
(the registered locomotion names). Nothing here imports :mod:`sb3_dcrl.envs`, the algorithms
or the benchmarks: the environments register their datasets here when imported.
"""

from sb3_dcrl.datasets import locomotion as _locomotion  # noqa: F401  (registers the locomotion names)
from sb3_dcrl.datasets.collect import EnvBatch, GymEnvs, collect_dataset, rollout
from sb3_dcrl.datasets.generate import KINDS, make_dataset
from sb3_dcrl.datasets.loaders import load_hdf5, load_npz, save_file, save_hdf5, save_npz
from sb3_dcrl.datasets.minari_io import load_minari, save_minari
from sb3_dcrl.datasets.offline import DatasetError, OfflineDataset
from sb3_dcrl.datasets.registry import (
    data_dir,
    load_dataset,
    register_dataset,
    register_dataset_maker,
    registered_datasets,
)
from sb3_dcrl.datasets.scores import D4RL_REF_SCORES, evaluate_normalized, normalized_score

__all__ = [
    "D4RL_REF_SCORES",
    "KINDS",
    "DatasetError",
    "EnvBatch",
    "GymEnvs",
    "OfflineDataset",
    "collect_dataset",
    "data_dir",
    "evaluate_normalized",
    "load_dataset",
    "load_hdf5",
    "load_minari",
    "load_npz",
    "make_dataset",
    "normalized_score",
    "register_dataset",
    "register_dataset_maker",
    "registered_datasets",
    "rollout",
    "save_file",
    "save_hdf5",
    "save_minari",
    "save_npz",
]
