"""``python -m sb3_dcrl.benchmark <experiment> [options]``: run one of the package's experiments.

Each experiment is a module of this package with ``add_arguments(parser)`` and ``main(args)``;
only the chosen one is imported, so an experiment's optional dependencies never block another.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: experiment name -> (module, one-line description)
EXPERIMENTS: dict[str, tuple[str, str]] = {
    "learning-check": ("sb3_dcrl.benchmark.learning_check", "DCRL_DFG vs behavior cloning on a mixed Pendulum dataset"),
    "throughput": ("sb3_dcrl.benchmark.throughput", "gradient steps/s of DCRL_DFG vs SB3 TD3, side by side"),
}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    listing = "\n".join(f"  {name:<22} {text}" for name, (_, text) in EXPERIMENTS.items())
    if not argv or argv[0] not in EXPERIMENTS:
        if argv and argv[0] not in ("-h", "--help"):
            print(f"Unknown experiment {argv[0]!r}.", file=sys.stderr)
        print(f"usage: python -m sb3_dcrl.benchmark EXPERIMENT [options]\n\nexperiments:\n{listing}")
        sys.exit(0 if argv and argv[0] in ("-h", "--help") else 2)
    name = argv[0]
    module_name, help_text = EXPERIMENTS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"python -m sb3_dcrl.benchmark {name}", description=help_text)
    module.add_arguments(parser)
    module.main(parser.parse_args(argv[1:]))


if __name__ == "__main__":
    main()
