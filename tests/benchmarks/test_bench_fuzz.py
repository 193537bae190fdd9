"""The long fuzz run of issue #10 (prints the counts table; run:
``pytest tests/benchmarks/test_bench_fuzz.py -m benchmarks -s``).

>= 2,000 seeded mutations over all 20 episodes of data/sample and the session index;
fails on any raw exception, hang or silent difference.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ helpers
from fuzz_mutations import MUTATIONS, SESSION_MUTATIONS, run_fuzz  # noqa: E402

pytestmark = pytest.mark.benchmarks
BAG_CASES_PER_KIND, INDEX_CASES_PER_KIND = 80, 20


def test_fuzz_long(tmp_path):
    report = run_fuzz(tmp_path, BAG_CASES_PER_KIND, index_cases_per_kind=INDEX_CASES_PER_KIND, seed=2, progress=True)
    print("\n" + report.table())
    assert len(report.results) == BAG_CASES_PER_KIND * len(MUTATIONS) + INDEX_CASES_PER_KIND * len(SESSION_MUTATIONS)
    assert len(report.results) >= 2000
    bugs = report.bugs()
    for r in bugs:
        print(f"BUG {r.outcome}: {r.episode} {r.kind} seed {r.seed} ({r.what}): {r.detail}")
    assert not bugs
