"""Data safety through the real command line: the cases of benchmarks/bench_data_safety.py, one test each.

Each case makes the mistake of a careless or hostile user on copies of a small simulated recording and
checks that the command ends with one clear line or a correct result, and that nothing of the user's is
deleted, overwritten or modified.
"""

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_data_safety", ROOT / "benchmarks" / "bench_data_safety.py")
safety = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = safety  # its dataclasses look their module up
_spec.loader.exec_module(safety)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return safety.prepare(tmp_path_factory.mktemp("safety"))


def test_every_case_is_here():
    assert len(safety.CASES) >= 13 and len({c.name for c in safety.CASES}) == len(safety.CASES)


@pytest.mark.slow
@pytest.mark.parametrize("case", safety.CASES, ids=[c.check.__name__ for c in safety.CASES])
def test_case(case, inputs):
    if case.needs_root and os.geteuid() != 0:
        pytest.skip("mounts a small tmpfs (a full disk), which needs root; CI runs as root")
    result = safety.run_case(case, inputs)
    assert result.ok, f"{case.name}: expected {case.expected}; observed {result.observed}; {result.problems}"
