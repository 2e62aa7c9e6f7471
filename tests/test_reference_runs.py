"""The committed reference runs (docs/reference/<task>/<algo>/seed_<k>/, the 10M-step table, and
docs/reference_2m/, the 2M-step row) reproduce from their config.json.

The suite re-runs the first iteration of each velocity task and algorithm's seed 0, and of CRPO's seed 0 on each
navigation task (a 10M-step run's 20,000-step iterations take a few seconds each, a navigation one about three
times a Hopper one, and the table grows to a few seeds of 7 algorithms on 4 tasks: the suite's 10 minutes hold
these); ``python -m algos.reproduce docs/reference*/*/*/seed_* --iterations 5`` checks 5 iterations of every run.
"""

from pathlib import Path

import pytest
import torch

from algos.reproduce import reproduce, same_arithmetic

torch.set_num_threads(1)

DOCS = Path(__file__).resolve().parents[1] / "docs"
FOLDERS = (DOCS / "reference", DOCS / "reference_2m")

def _checked_here(run: Path) -> bool:
    """Every algorithm's seed 0 on the velocity tasks; CRPO's alone on the navigation tasks (see the docstring)."""
    return run.parents[1].name.endswith("Velocity-v0") or run.parent.name == "crpo"


RUNS = sorted(path.parent for folder in FOLDERS for path in folder.glob("*/*/seed_0/config.json")
              if _checked_here(path.parent))


def test_there_are_reference_runs():
    assert all(any(run.is_relative_to(folder) for run in RUNS) for folder in FOLDERS)


@pytest.mark.parametrize("run", RUNS, ids=[str(run.relative_to(DOCS)) for run in RUNS])
def test_a_reference_runs_first_iterations_reproduce_bit_for_bit(run):
    reason = same_arithmetic(run.parents[2])
    if reason:
        pytest.skip(reason)
    assert reproduce(run, iterations=1) == []
