"""The fast fuzz run (issue #10): a few hundred seeded mutations of the sample's bags and
session index; fails on any raw exception, hang or silent difference.

The long run (>= 2,000 cases) is ``tests/benchmarks/test_bench_fuzz.py``.
"""
from __future__ import annotations

from fuzz_mutations import BUGS, MUTATIONS, SESSION_MUTATIONS, run_fuzz

CI_EPISODES = ["pipetting_0000", "erasing_0001", "fruit_0002", "insertion_0003"]  # one per task
CASES_PER_KIND = 6


def test_fuzz_ci(tmp_path):
    report = run_fuzz(tmp_path, CASES_PER_KIND, CI_EPISODES, index_cases_per_kind=CASES_PER_KIND, seed=1)
    print("\n" + report.table())
    assert len(report.results) == CASES_PER_KIND * (len(MUTATIONS) + len(SESSION_MUTATIONS))
    bugs = report.bugs()
    assert not bugs, "\n".join(f"{r.outcome}: {r.episode} {r.kind} seed {r.seed} ({r.what}): {r.detail}" for r in bugs)
    counts = report.counts()
    assert set(counts) <= set(BUGS) | {"identical", "flagged", "clear error"}
    # the damage must actually show: most mutations change what is read
    assert counts["flagged"] + counts["clear error"] > len(report.results) / 3
    flagged = [r for r in report.results if r.outcome == "flagged" and r.gate_excludes is not None]
    assert flagged and all(r.gate_excludes for r in flagged), [r.what for r in flagged if not r.gate_excludes]
