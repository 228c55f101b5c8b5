"""Atomic dataset writes: a temporary file beside the target, renamed into place when complete.

An interrupted write leaves no partial dataset under the target's name. The temporary file
(``.NAME.tmp-PID``) is removed when the write fails, when the process gets ``SIGTERM`` during
the write, and, for one left by a process killed outright (``SIGKILL``, power loss), by the next
write to the same target.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

_TMP_MARK = ".tmp-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove the ``.NAME.tmp-PID*`` files and folders beside ``path`` whose process has ended.

    :return: the removed paths
    """
    removed: list[Path] = []
    if not path.parent.is_dir():
        return removed
    for candidate in path.parent.glob(f".{path.name}{_TMP_MARK}*"):
        pid_text = candidate.name[len(f".{path.name}{_TMP_MARK}") :].split(".")[0]
        if not pid_text.isdigit() or int(pid_text) == os.getpid() or _pid_alive(int(pid_text)):
            continue
        _remove(candidate)
        removed.append(candidate)
    return removed


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@contextlib.contextmanager
def removed_on_sigterm(path: Path) -> Iterator[None]:
    """Remove ``path`` (file or folder) if ``SIGTERM`` arrives inside the block, then let the signal act.

    The previous handler runs after the removal; under the default one the process still ends by
    ``SIGTERM``. Outside the main thread (where Python cannot install handlers) the block runs as is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)

    def handler(signum: int, frame: FrameType | None) -> Any:
        _remove(path)
        signal.signal(signal.SIGTERM, previous)
        if callable(previous):
            return previous(signum, frame)
        if previous != signal.SIG_IGN:
            os.kill(os.getpid(), signal.SIGTERM)
        return None

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def atomic_path(path: Path, suffix: str = "") -> Iterator[Path]:
    """A temporary path ``.NAME.tmp-PID<suffix>`` beside ``path``; renamed to ``path`` when the block succeeds.

    Stale temporaries of ended processes are removed first; the temporary is removed when the
    block raises or the process gets ``SIGTERM``.

    :param path: the target
    :param suffix: appended to the temporary name (``np.savez`` insists on ``.npz``)
    """
    remove_stale_temporaries(path)
    tmp = path.with_name(f".{path.name}{_TMP_MARK}{os.getpid()}{suffix}")
    try:
        with removed_on_sigterm(tmp):
            yield tmp
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            _remove(tmp)
