"""Where a training step's time goes, from a py-spy profile of a running process.

Record a running grid cell (sampling costs little; nothing in the run changes), then summarise:

    pip install py-spy
    py-spy record --pid PID --rate 20 --duration 60 --format raw --nonblocking -o profile.txt
    python scripts/profile_breakdown.py profile.txt --under _train_step

Both tables give shares of all samples (other threads' included). The first: the functions called under
``--under``, each with every sample whose stack passes through it (inclusive). The second splits the samples
under ``--under`` by the line of that function and the call it makes there.
"""

from __future__ import annotations

import argparse
import collections
import re
from pathlib import Path

_FRAME = re.compile(r"(?P<name>.*) \((?P<file>.*):(?P<line>\d+)\)$")


def read_stacks(path: Path) -> list[tuple[list[str], int]]:
    """The stacks of a py-spy ``--format raw`` file, outermost frame first, with their sample counts."""
    stacks = []
    for line in path.read_text().splitlines():
        if line.strip():
            stack, count = line.rsplit(" ", 1)
            stacks.append((stack.split(";"), int(count)))
    return stacks


def _short(frame: str, keep_line: bool = False) -> str:
    match = _FRAME.match(frame)
    if match is None:
        return frame
    file = match["file"].split("site-packages/")[-1]
    return f"{match['name']} ({file}:{match['line']})" if keep_line else f"{match['name']} ({file})"


def _outermost(frames: list[str], function: str) -> int | None:
    """The depth of the outermost frame of ``function`` in a stack, or ``None`` where the stack has none."""
    return next((depth for depth, frame in enumerate(frames) if frame.startswith(function + " ")), None)


def inclusive_shares(stacks: list[tuple[list[str], int]], function: str) -> collections.Counter[str]:
    """Samples per function called under the outermost frame of ``function`` (file and name, every line),
    each sample counted once per function."""
    shares: collections.Counter[str] = collections.Counter()
    for frames, count in stacks:
        inner = _outermost(frames, function)
        if inner is not None:
            for name in {_short(frame) for frame in frames[inner + 1 :]}:
                shares[name] += count
    return shares


def split_under(stacks: list[tuple[list[str], int]], function: str) -> collections.Counter[tuple[str, str]]:
    """Samples under the outermost frame of ``function``: by its line and the frame it calls there."""
    parts: collections.Counter[tuple[str, str]] = collections.Counter()
    for frames, count in stacks:
        depth = _outermost(frames, function)
        if depth is not None:
            callee = _short(frames[depth + 1], keep_line=True) if depth + 1 < len(frames) else "(its own code)"
            parts[(_short(frames[depth], keep_line=True), callee)] += count
    return parts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("profile", type=Path, help="a py-spy record file written with --format raw")
    parser.add_argument("--under", default="_train_step", help="the function whose lines the second table splits")
    parser.add_argument("--top", type=int, default=30, help="rows per table")
    args = parser.parse_args()
    stacks = read_stacks(args.profile)
    total = sum(count for _, count in stacks)
    if total == 0:
        raise SystemExit(f"{args.profile} holds no samples.")
    parts = split_under(stacks, args.under)
    under = sum(parts.values())
    print(f"{total} samples, {100 * under / total:.1f}% under `{args.under}`\n")
    print(f"| share | function called under `{args.under}` (inclusive) |\n|---:|---|")
    for name, count in inclusive_shares(stacks, args.under).most_common(args.top):
        print(f"| {100 * count / total:.1f}% | `{name}` |")
    print(f"\n| share | line of `{args.under}` | calls |\n|---:|---|---|")
    for (line, callee), count in parts.most_common(args.top):
        print(f"| {100 * count / total:.1f}% | `{line}` | `{callee}` |")


if __name__ == "__main__":
    main()
