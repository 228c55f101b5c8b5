"""Checkpoints that resume training exactly: the model zip plus every random generator the training draws from.

SB3's ``save()`` keeps the networks, the optimiser states, ``lambda`` and the step counters, but not
the generators: the dataset sampler's, torch's global one (target smoothing noise), numpy's and
Python's. :func:`save_checkpoint` writes both parts; :func:`load_checkpoint` rebuilds the model,
re-attaches its dataset and restores the generators, so that training continued from a checkpoint
gives the same networks as training that never stopped (tested bit for bit with ``prefetch=False``,
see docs/benchmarks.md for prefetching).

A checkpoint is two files, ``<prefix>.zip`` and ``<prefix>.state.pt``::

    save_checkpoint(model, "runs/ckpt/step5000")
    model = load_checkpoint(DCRL_DFG, "runs/ckpt/step5000", env=env, dataset=data)
    model.learn(5000, reset_num_timesteps=False)

Take a checkpoint between ``learn()`` calls: with ``prefetch=True`` a checkpoint taken inside
``learn()`` (e.g. by a callback) loses the batch queued for the next step.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch as th

from sb3_dcrl.common.offline import DatasetSpec, OfflineAlgorithm

AlgorithmT = TypeVar("AlgorithmT", bound=OfflineAlgorithm)

#: Suffix of the generator states beside the model zip.
STATE_SUFFIX = ".state.pt"


def generator_states(model: OfflineAlgorithm) -> dict[str, Any]:
    """The states of every random generator training draws from, as tensors and numbers only."""
    _, keys, pos, has_gauss, cached = np.random.get_state()  # type: ignore[misc]
    version, python_state, gauss = random.getstate()
    assert model.replay_buffer is not None
    return {
        "torch": th.get_rng_state(),
        "numpy": {
            "keys": th.as_tensor(np.asarray(keys, dtype=np.int64)),
            "pos": pos,
            "has_gauss": has_gauss,
            "cached": cached,
        },
        "python": {"version": version, "state": list(python_state), "gauss": gauss},
        "sampler": model.replay_buffer.generator_state(),
        "extra": model._checkpoint_state(),
    }


def set_generator_states(model: OfflineAlgorithm, states: dict[str, Any]) -> None:
    """Restore the states saved by :func:`generator_states`."""
    th.set_rng_state(states["torch"])
    numpy_state = states["numpy"]
    keys = numpy_state["keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, numpy_state["pos"], numpy_state["has_gauss"], numpy_state["cached"]))
    python_state = states["python"]
    random.setstate((python_state["version"], tuple(python_state["state"]), python_state["gauss"]))
    assert model.replay_buffer is not None
    model.replay_buffer.set_generator_state(states["sampler"])
    model._load_checkpoint_state(states["extra"])


def save_checkpoint(model: OfflineAlgorithm, prefix: str | Path) -> None:
    """Write ``<prefix>.zip`` (``model.save``) and ``<prefix>.state.pt`` (the generators).

    :param model: a model with its dataset attached
    :param prefix: path of the checkpoint without suffix
    """
    model.save(f"{prefix}.zip")
    th.save(generator_states(model), f"{prefix}{STATE_SUFFIX}")


def load_checkpoint(
    cls: type[AlgorithmT], prefix: str | Path, env: Any, dataset: DatasetSpec, device: th.device | str = "auto"
) -> AlgorithmT:
    """The model of :func:`save_checkpoint`, with ``dataset`` attached and its generators restored.

    :param cls: the algorithm class (e.g. ``DCRL_DFG``)
    :param prefix: path of the checkpoint without suffix
    :param env: the environment (spaces and evaluation)
    :param dataset: the dataset the model was training on (an ``OfflineDataset``, a path or a name)
    :param device: PyTorch device
    """
    state_path = Path(f"{prefix}{STATE_SUFFIX}")
    if not state_path.is_file():
        raise FileNotFoundError(f"{state_path} is missing: {prefix} is not a complete checkpoint of save_checkpoint().")
    model = cls.load(f"{prefix}.zip", env=env, device=device)
    model.set_dataset(dataset)
    # weights_only: the file holds tensors and numbers only, so loading it runs no code.
    set_generator_states(model, th.load(state_path, weights_only=True))
    return model
