"""Offline datasets: the :class:`OfflineDataset` container, loaders, registry and scores."""

from sb3_dcrl.datasets.loaders import load_dataset, load_hdf5, load_npz, save_hdf5, save_npz
from sb3_dcrl.datasets.offline import DatasetError, OfflineDataset
from sb3_dcrl.datasets.registry import data_dir, register_dataset, registered_datasets

__all__ = [
    "DatasetError",
    "OfflineDataset",
    "data_dir",
    "load_dataset",
    "load_hdf5",
    "load_npz",
    "register_dataset",
    "registered_datasets",
    "save_hdf5",
    "save_npz",
]
