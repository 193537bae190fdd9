"""Kill tests (issue #10): ``kill -9`` of ``process`` then a rerun gives a byte-identical
dataset, no orphan workers and no leftover partial folders; a second concurrent run into
the same output folder is refused with a clear message.

CI kills once, on a tiny synthetic session; ``tests/benchmarks/test_bench_kill.py``
kills at many moments of every stage.
"""
from __future__ import annotations

import time

import pytest
from dataset_fixtures import make_session
from kill_runs import dataset_files, kill_and_rerun, leftovers, run_process

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 2-episode synthetic session and a clean run of it: (session, dataset files, wall s).
    Every run goes beside the clean one (the dataset records the session's relative path)."""
    root = tmp_path_factory.mktemp("kill")
    session = make_session(root / "session", episodes=2, duration_s=1.5)
    t0 = time.monotonic()
    res = run_process(session, root / "clean")
    assert res.returncode == 0, res.stderr[-2000:]
    return session, dataset_files(root / "clean"), time.monotonic() - t0


def test_a_second_concurrent_run_is_refused_clearly(tiny):
    """A run into an output folder whose lock a live process holds refuses, naming that pid,
    and leaves the folder alone; once the holder is gone the run completes. The holder is
    this test process (a real first run may finish a tiny session before a second starts)."""
    import os

    from dexvitac_lib.safety import OutputLock

    session, clean, _ = tiny
    out = session.parent / "concurrent"
    with OutputLock(out, "process"):
        second = run_process(session, out)
        assert second.returncode == 2
        assert f"in use by another 'process' run (pid {os.getpid()}" in second.stderr
        assert "Traceback" not in second.stderr
        assert sorted(p.name for p in out.iterdir()) == [".dexvitac.lock"]  # nothing written beside the lock
    assert run_process(session, out).returncode == 0
    assert dataset_files(out) == clean and leftovers(out) == []


def test_kill_9_then_rerun_gives_the_same_dataset(tiny):
    session, clean, _ = tiny
    # during the export (its partial folder exists), after the pool stages ran their workers
    r = kill_and_rerun(session, session.parent / "killed", delay_s=0.3, after=".lerobot.partial-*")
    assert ".dexvitac.lock" in r.stage_dirs_at_kill, "the run ended before the kill"
    assert r.orphans == []
    assert r.rerun.returncode == 0, r.rerun.stderr[-2000:]
    assert r.files == clean
    assert r.leftovers == []
