"""scripts/profile_breakdown.py: the shares it reads from a py-spy raw profile."""

import importlib.util
from pathlib import Path

_SPEC = importlib.util.spec_from_file_location(
    "profile_breakdown", Path(__file__).resolve().parents[1] / "scripts" / "profile_breakdown.py"
)
assert _SPEC is not None and _SPEC.loader is not None
profile_breakdown = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(profile_breakdown)

RAW = """main (run.py:3);_train_step (algo.py:10);backward (torch/_tensor.py:5) 6
main (run.py:3);_train_step (algo.py:12);search (/x/site-packages/sb3_dcrl/c.py:7);refine (/x/site-packages/sb3_dcrl/c.py:9) 3
main (run.py:3);_train_step (algo.py:12);search (/x/site-packages/sb3_dcrl/c.py:8) 1
_bootstrap (threading.py:1);_worker (thread.py:2) 5
"""


def test_shares_count_each_sample_once_per_function_and_split_by_line(tmp_path: Path) -> None:
    path = tmp_path / "profile.txt"
    path.write_text(RAW)
    stacks = profile_breakdown.read_stacks(path)
    assert sum(count for _, count in stacks) == 15
    shares = profile_breakdown.inclusive_shares(stacks, "_train_step")
    # search appears on two lines of one file: one function, 3 + 1 samples; the worker thread is not under the step.
    assert shares == {"backward (torch/_tensor.py)": 6, "search (sb3_dcrl/c.py)": 4, "refine (sb3_dcrl/c.py)": 3}
    parts = profile_breakdown.split_under(stacks, "_train_step")
    assert parts == {
        ("_train_step (algo.py:10)", "backward (torch/_tensor.py:5)"): 6,
        ("_train_step (algo.py:12)", "search (sb3_dcrl/c.py:7)"): 3,
        ("_train_step (algo.py:12)", "search (sb3_dcrl/c.py:8)"): 1,
    }
