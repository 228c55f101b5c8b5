"""Registered names of the D4RL-style locomotion datasets, e.g. ``load_dataset("hopper-medium-v5")``.

Each name ``{task}-{kind}-v5`` (task: hopper, halfcheetah, walker2d, ant; kind: see
:data:`~sb3_dcrl.datasets.generate.KINDS`) resolves to the file ``{name}.hdf5`` in
:func:`~sb3_dcrl.datasets.registry.data_dir` (``$SB3_DCRL_DATA``, default
``~/.sb3_dcrl/datasets``). Nothing is downloaded: a missing file gives an error with the
``make`` command that builds it. That command trains its own SAC behavior policy; pass
``--policy ZIP`` (and ``--expert-policy ZIP`` for medium-expert) to use policies you have.
"""

from __future__ import annotations

from sb3_dcrl.datasets.generate import KINDS
from sb3_dcrl.datasets.registry import data_dir, register_dataset
from sb3_dcrl.datasets.scores import GYM_TASKS

#: Task families with registered datasets.
TASKS = ("hopper", "halfcheetah", "walker2d", "ant")

#: Gymnasium version of the tasks the names refer to.
VERSION = "v5"


def dataset_name(task: str, kind: str) -> str:
    """``hopper-medium-v5`` for ``("hopper", "medium")``."""
    return f"{task}-{kind}-{VERSION}"


def make_command(task: str, kind: str, path: str | None = None) -> str:
    """The CLI command that creates the registered file of ``task`` / ``kind`` (at ``path``, default in
    :func:`data_dir`)."""
    path = path or str(data_dir() / f"{dataset_name(task, kind)}.hdf5")
    return f"python -m sb3_dcrl.datasets make --env {GYM_TASKS[task]}-{VERSION} --kind {kind} --out {path}"


def register_locomotion_datasets() -> None:
    """Register ``{task}-{kind}-v5`` for every task and kind (idempotent)."""
    for task in TASKS:
        for kind in KINDS:
            name = dataset_name(task, kind)
            register_dataset(
                name,
                filename=f"{name}.hdf5",
                # {path} is filled in when the error is raised, so $SB3_DCRL_DATA may change later.
                make_command=make_command(task, kind, path="{path}"),
                description=f"D4RL-style {kind} dataset of {GYM_TASKS[task]}-{VERSION}",
            )


register_locomotion_datasets()
