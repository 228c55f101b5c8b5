"""Statistics of Go1 dataset files (the table of docs/go1.md).

Run: python scripts/go1_dataset_stats.py FILE [FILE ...]
"""

import sys

from sb3_dcrl.datasets import load_dataset

print("| dataset | transitions | episodes | return (mean ± std) | fall rate | reward / step | action std |")
print("|---|---|---|---|---|---|---|")
for path in sys.argv[1:]:
    data = load_dataset(path)
    meta = data.metadata
    print(
        f"| {meta['kind']} | {len(data)} | {meta['n_episodes']} | {meta['return_mean']:.0f} ± {meta['return_std']:.0f} | "
        f"{meta['fall_rate']:.3f} | {data.rewards.mean():.3f} | {data.actions.std(axis=0).mean():.3f} |"
    )
