"""Reading and writing :class:`OfflineDataset` files: D4RL HDF5 layout, ``.npz`` and local Minari datasets.

``load_dataset(spec)`` is the one entry point: ``spec`` is an :class:`OfflineDataset`, a path
(``.hdf5``/``.h5``/``.npz``), ``"minari:<dataset_id>"`` or a registered name (see
:mod:`sb3_dcrl.datasets.registry`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_dcrl.datasets.offline import FIELDS, DatasetError, OfflineDataset

HDF5_SUFFIXES = (".hdf5", ".h5")


def load_dataset(spec: OfflineDataset | str | os.PathLike, **kwargs: Any) -> OfflineDataset:
    """Load a dataset from an :class:`OfflineDataset`, a file path, ``"minari:<id>"`` or a registered name.

    :param spec: what to load
    :param kwargs: passed to the loader (for example ``derive_next_observations`` for HDF5)
    :return: the dataset
    """
    if isinstance(spec, OfflineDataset):
        return spec
    if not isinstance(spec, (str, os.PathLike)):
        raise TypeError(f"Cannot load a dataset from {type(spec).__name__}: pass an OfflineDataset, a path or a name.")
    text = os.fspath(spec)
    if text.startswith("minari:"):
        from sb3_dcrl.datasets.minari_io import load_minari

        return load_minari(text[len("minari:") :], **kwargs)
    path = Path(text).expanduser()
    suffix = path.suffix.lower()
    if suffix in HDF5_SUFFIXES or suffix == ".npz":
        if not path.is_file():
            raise FileNotFoundError(f"Dataset file not found: '{path}'.")
        return load_hdf5(path, **kwargs) if suffix in HDF5_SUFFIXES else load_npz(path)
    from sb3_dcrl.datasets.registry import resolve_registered

    return resolve_registered(text)


# ---------------------------------------------------------------------------------------------- HDF5
def load_hdf5(path: str | os.PathLike, derive_next_observations: bool | None = None) -> OfflineDataset:
    """Load a file in the D4RL HDF5 layout.

    Required keys: ``observations``, ``actions``, ``rewards``, ``terminals``; optional:
    ``timeouts`` (all ``False`` when absent), ``next_observations`` and ``metadata/*`` attributes.
    Without ``next_observations`` they are derived as D4RL's ``qlearning_dataset`` does:
    ``s'_i = s_{i+1}``; the step of each time-out and the file's last step are dropped (their next
    state is not in the file). Without ``timeouts`` in the file nothing but the last step is
    dropped (D4RL would guess time-outs from the env's step limit).

    :param path: file path
    :param derive_next_observations: force (``True``) or forbid (``False``) the derivation;
        by default derive only when the key is missing
    """
    import h5py

    path = Path(path)
    with h5py.File(path, "r") as f:
        missing = [key for key in ("observations", "actions", "rewards", "terminals") if key not in f]
        if missing:
            raise DatasetError(f"HDF5 file '{path}' lacks the required key(s) {missing} (D4RL layout expected).")
        arrays = {key: f[key][()] for key in ("observations", "actions", "rewards", "terminals")}
        n = len(arrays["observations"])
        arrays["timeouts"] = f["timeouts"][()] if "timeouts" in f else np.zeros(n, dtype=bool)
        has_next = "next_observations" in f
        if has_next:
            arrays["next_observations"] = f["next_observations"][()]
        metadata = _read_hdf5_metadata(f)
    for key in ("actions", "rewards", "terminals", "timeouts"):
        if len(arrays[key]) != n:
            raise DatasetError(f"Length mismatch in '{path}': '{key}' has {len(arrays[key])} entries, 'observations' {n}.")
    derive = (not has_next) if derive_next_observations is None else derive_next_observations
    if derive:
        arrays = _derive_next_observations(arrays)
    elif not has_next:
        raise DatasetError(
            f"HDF5 file '{path}' lacks the key 'next_observations' and derive_next_observations=False forbids deriving it."
        )
    metadata.setdefault("source", str(path))
    return OfflineDataset(**arrays, metadata=metadata)


def _derive_next_observations(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """D4RL's ``qlearning_dataset`` (``terminate_on_end=False``, file with ``timeouts``).

    D4RL loops over ``i < N - 1`` with ``s'_i = s_{i+1}`` and skips every step whose
    ``timeouts[i]`` is set (its next state is not in the file), so the file's last step is
    always dropped, terminal or not. A terminal step keeps ``s_{i+1}`` (the next episode's
    first state) as its ``s'``; it is never bootstrapped from. Unlike D4RL, which returns no
    time-outs, the transition kept just before a dropped step (and the last kept one) is
    marked a time-out, so episode boundaries survive.
    """
    obs = arrays["observations"]
    n = len(obs)
    terminals = np.asarray(arrays["terminals"]).astype(bool).reshape(n)
    timeouts = np.asarray(arrays["timeouts"]).astype(bool).reshape(n)
    keep = ~timeouts
    keep[-1] = False  # D4RL stops at N - 1: the last step has no next observation in the file
    kept_idx = np.flatnonzero(keep)
    if len(kept_idx) == 0:
        raise DatasetError(
            f"No transition is left after deriving 'next_observations' from {n} step(s): "
            "every step is a time-out or the file's last step."
        )
    out = {key: np.asarray(value)[kept_idx] for key, value in arrays.items() if key != "next_observations"}
    out["next_observations"] = np.asarray(obs)[kept_idx + 1]
    out["terminals"] = terminals[kept_idx]
    # The kept transition before a dropped step ends its episode here: mark it a time-out.
    ends_here = np.ones(len(kept_idx), dtype=bool)
    ends_here[:-1] = np.diff(kept_idx) > 1
    out["timeouts"] = ends_here & ~out["terminals"]
    return out


def _read_hdf5_metadata(f: Any) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    for key, value in f.attrs.items():
        meta[key] = _decode(value)
    if "metadata" in f:
        group = f["metadata"]
        for key, value in group.attrs.items():
            meta[key] = _decode(value)
        for key in group:
            meta[key] = _decode(group[key][()])
    if "json" in meta and isinstance(meta["json"], str):
        meta.update(json.loads(meta.pop("json")))
    return meta


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_hdf5(dataset: OfflineDataset, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``dataset`` in the D4RL HDF5 layout (with ``next_observations``), atomically.

    The file is written to a temporary name beside ``path`` and renamed, so an interrupted
    write never leaves a corrupt dataset. Metadata is stored as JSON in ``metadata/json``.
    """
    import h5py

    path = Path(path)
    _check_writable(path, overwrite)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            for name in FIELDS:
                f.create_dataset(name, data=getattr(dataset, name), compression=None)
            group = f.create_group("metadata")
            group.attrs["json"] = json.dumps(_jsonable(dataset.metadata))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ---------------------------------------------------------------------------------------------- npz
def load_npz(path: str | os.PathLike) -> OfflineDataset:
    """Load a ``.npz`` file holding the six arrays of :data:`FIELDS` (``timeouts`` optional)
    and optionally a JSON string ``metadata``."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as data:
        keys = set(data.files)
        missing = [key for key in FIELDS if key not in keys and key != "timeouts"]
        if missing:
            raise DatasetError(f"NPZ file '{path}' lacks the required key(s) {missing}.")
        arrays = {key: data[key] for key in FIELDS if key in keys}
        if "timeouts" not in arrays:
            arrays["timeouts"] = np.zeros(len(arrays["observations"]), dtype=bool)
        metadata = json.loads(str(data["metadata"])) if "metadata" in keys else {}
    metadata.setdefault("source", str(path))
    return OfflineDataset(**arrays, metadata=metadata)


def save_npz(dataset: OfflineDataset, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``dataset`` as an uncompressed ``.npz`` file, atomically."""
    path = Path(path)
    _check_writable(path, overwrite)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    try:
        arrays: dict[str, Any] = {**dataset.to_dict(), "metadata": np.array(json.dumps(_jsonable(dataset.metadata)))}
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ---------------------------------------------------------------------------------------------- utils
def _check_writable(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise FileExistsError(f"'{path}' already exists; pass overwrite=True (CLI: --overwrite) to replace it.")
    path.parent.mkdir(parents=True, exist_ok=True)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)
