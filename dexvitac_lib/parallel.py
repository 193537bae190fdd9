"""Per-episode work in a process pool, in order, with a progress bar.

Every offline stage (align, denoise, retarget, replay) maps one picklable job per
episode through :func:`map_episodes`; one worker (or one job) runs in this process,
which keeps tracebacks and debuggers simple.

Workers die with their parent: on Linux each asks the kernel for SIGKILL when its
parent exits (``prctl(PR_SET_PDEATHSIG)``), so a ``kill -9`` of a run leaves no worker
behind holding memory or writing into the output folder.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Sequence

from tqdm.auto import tqdm

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int) -> None:
    """Pool initializer: SIGKILL this worker when its parent dies (Linux; elsewhere a no-op)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the request was made
        os._exit(1)


def map_episodes(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, desc: str,
                 progress: bool = True) -> list[Any]:
    """``[fn(job) for job in jobs]``, in ``workers`` processes when there is more than one
    of each, with a tqdm bar labelled ``desc`` (hidden when ``progress`` is false).

    ``fn`` must be a module-level function and every job picklable.
    """
    results: list[Any] = []
    with tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress) as bar:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                results.append(fn(job))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers, initializer=_die_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                for res in pool.map(fn, jobs):
                    results.append(res)
                    bar.update()
    return results
