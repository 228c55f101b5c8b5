"""``python -m zoo_plugins.record_video``: rl-zoo3's ``record_video`` with the DCRL algorithms registered.

Takes every argument of ``python -m rl_zoo3.record_video``::

    python -m zoo_plugins.record_video --algo dcrl_dfg --env ToyCarTracking-v0 -f logs/ -n 200
"""

from __future__ import annotations

import runpy

from zoo_plugins import register


def main() -> None:
    """Register the algorithms, then run rl-zoo3's ``record_video`` script.

    rl-zoo3 keeps that script's code under ``if __name__ == "__main__"``, so it is run as a module.
    """
    register()
    runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
