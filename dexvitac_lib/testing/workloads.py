"""Workloads and faults for the executor's tests and benchmarks: jobs that kill their own
worker (retries), an empty job (per-task overhead), and worker setups
(``parallel.Executor(worker_setup=...)``) that make a real stage's worker die mid-episode or
miss an input. They live in the package so that every backend's workers can import them;
the faults reach the workers as arguments, so they work on workers that share nothing with
the driver (spawned pool workers, Ray).
"""
from __future__ import annotations

import fcntl
import importlib
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path


def _count_attempt(count: Path) -> int:
    """Add one to the attempt counter in the file ``count`` (shared by every worker that sees
    it) and return the new count."""
    with open(count, "a+") as f:  # one worker at a time: the lock goes with the file
        fcntl.flock(f, fcntl.LOCK_EX)
        f.seek(0)
        n = int(f.read() or 0) + 1
        f.seek(0)
        f.truncate()
        f.write(str(n))
    return n


def _die() -> None:
    time.sleep(0.05)  # mid-job, not at its first instruction
    os.kill(os.getpid(), signal.SIGKILL)


def kill_worker(job: tuple[str, int, int]) -> dict[str, int]:
    """``(folder, value, kills)``: SIGKILL this worker on the first ``kills`` attempts of the
    job (counted in ``folder/attempts-<value>``), then return ``{"value", "attempts"}``."""
    folder, value, kills = job
    n = _count_attempt(Path(folder) / f"attempts-{value}")
    if n <= kills:
        _die()
    return {"value": value, "attempts": n}


@dataclass(frozen=True)
class KillInside:
    """A worker setup: this worker SIGKILLs itself inside ``module.function`` (looked up by
    name at call time, e.g. ``dexvitac_lib.dataset.export``, ``load_episode_frames``) when
    one of the call's arguments is ``arg`` as a string (e.g. an episode id), on the first
    ``kills`` such calls over all workers (counted in the file ``count``).
    """

    module: str
    function: str
    arg: str
    count: str
    kills: int = 1

    def __call__(self) -> None:
        mod = importlib.import_module(self.module)
        real = getattr(mod, self.function)

        def killing(*args, **kw):
            if self.arg in (str(a) for a in (*args, *kw.values())) and _count_attempt(Path(self.count)) <= self.kills:
                _die()
            return real(*args, **kw)

        setattr(mod, self.function, killing)


@dataclass(frozen=True)
class HidePaths:
    """A worker setup: this worker does not see ``paths`` (absolute, as the driver resolves
    them), as on a node that lacks the shared file system."""

    paths: tuple[str, ...]

    def __call__(self) -> None:
        from dexvitac_lib import parallel

        sees = parallel._worker_sees
        parallel._worker_sees = lambda p: p not in self.paths and sees(p)


def lost_record(job: tuple[str, int, int], reason: str) -> dict[str, object]:
    """The failure record of :func:`kill_worker`'s job whose worker died on every attempt."""
    return {"value": job[1], "status": "error", "error": reason}


def no_op(job: int) -> int:
    """An empty task (the executor's per-task overhead)."""
    return job

