"""Named datasets and :func:`load_dataset`, the one entry point that loads any dataset spec.

``load_dataset("toycar-p50")`` or ``dataset: hopper-medium-v5`` in an RL-Zoo yml file. A name
resolves either to a *factory* (a function that builds the dataset in memory, used
for the package's synthetic datasets) or to a file in the local dataset folder,
``$SB3_DCRL_DATA`` (default ``~/.sb3_dcrl/datasets``). A missing file gives an error with the
command that creates it. Modules register their names when imported: the locomotion names in
:mod:`sb3_dcrl.datasets.locomotion`, the toy car's and Go1's in :mod:`sb3_dcrl.envs` (imported by
``import sb3_dcrl``). This module imports nothing above :mod:`sb3_dcrl.datasets`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_dcrl.datasets.loaders import FILE_SUFFIXES, HDF5_SUFFIXES, from_arrays, load_hdf5, load_npz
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
        """The file of a file-backed name in :func:`data_dir` (None for a factory)."""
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
    return dict(_REGISTRY)


def resolve_registered(name: str) -> OfflineDataset:
    """Build or load the registered dataset ``name``."""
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
    data = load_file(path)
    data.metadata.setdefault("name", name)
    return data


#: ``maker(env_id, kind, n_transitions, seed, progress_bar) -> OfflineDataset``
DatasetMaker = Callable[[str, str, int, int, bool], OfflineDataset]


@dataclass(frozen=True)
class MakerEntry:
    """A registered dataset maker: the scripted behaviour of an environment family."""

    maker: DatasetMaker
    kinds: tuple[str, ...]
    description: str
    command: str


_MAKERS: dict[str, MakerEntry] = {}


def register_dataset_maker(
    env_id: str, maker: DatasetMaker, kinds: tuple[str, ...], description: str, command: str = ""
) -> None:
    """Register the scripted behaviour that ``datasets make --env ENV_ID`` uses when no ``--policy`` is given.

    :param env_id: Gymnasium id
    :param maker: builds a dataset of a kind
    :param kinds: the kinds it makes
    :param description: what the behaviour is (printed by the CLI)
    :param command: the environment's own command line, for the messages
    """
    _MAKERS[env_id] = MakerEntry(maker, tuple(kinds), description, command)


def dataset_maker(env_id: str) -> MakerEntry | None:
    """The maker registered for ``env_id``, if any."""
    return _MAKERS.get(env_id)


def load_file(path: str | os.PathLike, **kwargs: Any) -> OfflineDataset:
    """Load a ``.hdf5`` / ``.h5`` (D4RL layout) or ``.npz`` file, chosen by its suffix.

    :param path: the file
    :param kwargs: passed to :func:`~sb3_dcrl.datasets.loaders.load_hdf5`
    :raises FileNotFoundError: no such file
    :raises DatasetError: unreadable (truncated, corrupt) or malformed file
    """
    path = Path(path).expanduser()
    if path.suffix.lower() not in FILE_SUFFIXES:
        raise ValueError(f"'{path}' has the suffix '{path.suffix}'; dataset files end in {', '.join(FILE_SUFFIXES)}.")
    if not path.is_file():
        raise FileNotFoundError(f"Dataset file not found: '{path}'.")
    return load_hdf5(path, **kwargs) if path.suffix.lower() in HDF5_SUFFIXES else load_npz(path)


def load_dataset(spec: OfflineDataset | Mapping[str, Any] | str | os.PathLike, **kwargs: Any) -> OfflineDataset:
    """Load a dataset from an :class:`OfflineDataset`, a dictionary of arrays, a file path, ``"minari:<id>"``
    or a registered name.

    :param spec: what to load: an :class:`OfflineDataset` is returned as is; a dictionary with D4RL's key
        names (what ``d4rl.qlearning_dataset(env)`` or ``env.get_dataset()`` returns) is read by
        :func:`~sb3_dcrl.datasets.loaders.from_arrays`; a path ending in ``.hdf5``, ``.h5`` or ``.npz`` is
        read; ``minari:<id>`` reads a local Minari dataset; anything else is looked up in the registry
    :param kwargs: passed to the loader (for example ``derive_next_observations`` for HDF5 or a dictionary)
    :return: the dataset
    """
    if isinstance(spec, OfflineDataset):
        return spec
    if isinstance(spec, Mapping):
        return from_arrays(spec, **kwargs)
    if not isinstance(spec, (str, os.PathLike)):
        raise TypeError(
            f"Cannot load a dataset from {type(spec).__name__}: pass an OfflineDataset, a dictionary of arrays, "
            "a path or a name."
        )
    text = os.fspath(spec)
    if text.startswith("minari:"):
        from sb3_dcrl.datasets.minari_io import load_minari  # minari is an optional dependency

        return load_minari(text[len("minari:") :], **kwargs)
    if Path(text).suffix.lower() in FILE_SUFFIXES:
        return load_file(text, **kwargs)
    return resolve_registered(text)
