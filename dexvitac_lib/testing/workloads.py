"""Workloads for the executor's tests and benchmarks: jobs that kill their own worker
(retries) and an empty job (per-task overhead). They live in the package so that every
backend's workers can import them.
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def kill_worker(job: tuple[str, int, int]) -> dict[str, int]:
    """``(folder, value, kills)``: SIGKILL this worker on the first ``kills`` attempts of the
    job (counted in ``folder/attempts-<value>``), then return ``{"value", "attempts"}``."""
    folder, value, kills = job
    count = Path(folder) / f"attempts-{value}"
    n = (int(count.read_text()) if count.exists() else 0) + 1
    count.write_text(str(n))
    if n <= kills:
        time.sleep(0.05)  # mid-job, not at its first instruction
        os.kill(os.getpid(), signal.SIGKILL)
    return {"value": value, "attempts": n}


def lost_record(job: tuple[str, int, int], reason: str) -> dict[str, object]:
    """The failure record of :func:`kill_worker`'s job whose worker died on every attempt."""
    return {"value": job[1], "status": "error", "error": reason}


def no_op(job: int) -> int:
    """An empty task (the executor's per-task overhead)."""
    return job

