"""Kill benchmark of issue #10 (prints one line per kill; run:
``pytest tests/benchmarks/test_bench_kill.py -m benchmarks -s``).

``kill -9`` of ``process`` at seeded moments of every stage (a random delay after the
stage's folder appears: aligned, denoised, retargeted, the export's partial folder), each
followed by a rerun: every rerun's dataset must be byte-identical to the clean run's,
with no orphan worker and no leftover partial folder.
"""
from __future__ import annotations

import random
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ helpers
from dataset_fixtures import make_session  # noqa: E402
from kill_runs import dataset_files, kill_and_rerun, run_process  # noqa: E402

pytestmark = pytest.mark.benchmarks
STAGE_FOLDERS = ("aligned", "denoised", "retargeted", ".lerobot.partial-*")
KILLS_PER_STAGE = 2


def test_kill_at_random_moments(tmp_path):
    session = make_session(tmp_path / "session", episodes=2, duration_s=1.5)
    t0 = time.monotonic()
    assert run_process(session, tmp_path / "clean").returncode == 0
    wall_s = time.monotonic() - t0
    clean = dataset_files(tmp_path / "clean")
    rng = random.Random(10)
    bad = 0
    for k, (after, _) in enumerate((s, i) for s in STAGE_FOLDERS for i in range(KILLS_PER_STAGE)):
        delay = rng.uniform(0.0, 2.0)
        r = kill_and_rerun(session, tmp_path / f"run{k}", delay, after=after)
        in_run = ".dexvitac.lock" in r.stage_dirs_at_kill
        ok = r.rerun.returncode == 0 and r.files == clean and not r.orphans and not r.leftovers
        bad += not ok
        print(f"kill {k}: {delay:.2f} s after {after} appeared (clean run {wall_s:.1f} s; killed mid-run {in_run}; "
              f"folders then {r.stage_dirs_at_kill}): orphans {r.orphans}, leftovers {r.leftovers}, "
              f"rerun rc {r.rerun.returncode}, dataset identical {r.files == clean}")
    assert bad == 0
