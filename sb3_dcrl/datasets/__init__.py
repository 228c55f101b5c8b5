"""Offline datasets: the :class:`OfflineDataset` container, loaders, generation, registry and scores."""

from sb3_dcrl.datasets.generate import KINDS, make_dataset
from sb3_dcrl.datasets.loaders import load_dataset, load_hdf5, load_npz, save_hdf5, save_npz
from sb3_dcrl.datasets.minari_io import load_minari, save_minari
from sb3_dcrl.datasets.offline import DatasetError, OfflineDataset
from sb3_dcrl.datasets.registry import data_dir, register_dataset, registered_datasets
from sb3_dcrl.datasets.scores import D4RL_REF_SCORES, evaluate_normalized, normalized_score

__all__ = [
    "D4RL_REF_SCORES",
    "KINDS",
    "DatasetError",
    "OfflineDataset",
    "data_dir",
    "evaluate_normalized",
    "load_dataset",
    "load_hdf5",
    "load_minari",
    "load_npz",
    "make_dataset",
    "normalized_score",
    "register_dataset",
    "registered_datasets",
    "save_hdf5",
    "save_minari",
    "save_npz",
]
