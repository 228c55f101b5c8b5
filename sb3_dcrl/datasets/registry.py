"""Named datasets: ``load_dataset("toycar-p50")`` or ``dataset: hopper-medium-v5`` in an RL-Zoo yml file.

A name resolves either to a *factory* (a function that builds the dataset in memory, used
for the package's synthetic datasets) or to a file in the local dataset folder,
``$SB3_DCRL_DATA`` (default ``~/.sb3_dcrl/datasets``). A missing file gives an error with the
command that creates it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sb3_dcrl.datasets.offline import OfflineDataset

DATA_DIR_ENV = "SB3_DCRL_DATA"


def data_dir() -> Path:
    """The local dataset folder: ``$SB3_DCRL_DATA`` or ``~/.sb3_dcrl/datasets``."""
    return Path(os.environ.get(DATA_DIR_ENV, "~/.sb3_dcrl/datasets")).expanduser()


@dataclass(frozen=True)
class DatasetEntry:
    """A registered dataset name."""

    name: str
    factory: Callable[[], OfflineDataset] | None = None
    filename: str | None = None
    make_command: str | None = None
    description: str = ""

    def path(self) -> Path | None:
        return None if self.filename is None else data_dir() / self.filename


_REGISTRY: dict[str, DatasetEntry] = {}


def register_dataset(
    name: str,
    factory: Callable[[], OfflineDataset] | None = None,
    filename: str | None = None,
    make_command: str | None = None,
    description: str = "",
) -> None:
    """Register a dataset name, backed by a ``factory`` or by ``filename`` in :func:`data_dir`."""
    if (factory is None) == (filename is None):
        raise ValueError("register_dataset() needs exactly one of 'factory' and 'filename'.")
    _REGISTRY[name] = DatasetEntry(name, factory, filename, make_command, description)


def registered_datasets() -> dict[str, DatasetEntry]:
    """A copy of the registry."""
    _ensure_builtin()
    return dict(_REGISTRY)


def resolve_registered(name: str) -> OfflineDataset:
    """Build or load the registered dataset ``name``."""
    _ensure_builtin()
    if name not in _REGISTRY:
        close = sorted(n for n in _REGISTRY if name.split("-")[0] in n)[:8]
        hint = f" Similar names: {', '.join(close)}." if close else ""
        raise FileNotFoundError(
            f"Unknown dataset '{name}': not a file path (.hdf5, .h5, .npz), not 'minari:<id>' and not a registered name.{hint}"
        )
    entry = _REGISTRY[name]
    if entry.factory is not None:
        return entry.factory()
    path = entry.path()
    assert path is not None
    if not path.is_file():
        how = f"\nCreate it with:\n    {entry.make_command.format(path=path)}" if entry.make_command else ""
        raise FileNotFoundError(f"Dataset '{name}' is registered but its file '{path}' does not exist.{how}")
    from sb3_dcrl.datasets.loaders import load_dataset

    data = load_dataset(path)
    data.metadata.setdefault("name", name)
    return data


_BUILTIN_LOADED = False


def _ensure_builtin() -> None:
    """Import the modules that register the package's own dataset names (lazily, to keep imports light)."""
    global _BUILTIN_LOADED
    if _BUILTIN_LOADED:
        return
    _BUILTIN_LOADED = True
    import importlib

    for module in ("sb3_dcrl.envs.toy_car", "sb3_dcrl.envs.go1", "sb3_dcrl.datasets.locomotion"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
