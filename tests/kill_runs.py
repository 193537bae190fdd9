"""``kill -9`` of ``python -m dexvitac_lib process`` at chosen moments (test helper, issue #10).

:func:`kill_and_rerun` starts ``process`` into a folder, kills it with SIGKILL after a
delay (its pool workers must die by themselves), reruns it to completion and returns what
a test checks: the dataset's files, the workers left alive, leftover partial folders.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the completion marker holds input mtimes, so it differs between two output folders
VOLATILE = {"_COMPLETE.json"}


def process_cmd(session: Path, out: Path, workers: int = 2) -> list[str]:
    return [sys.executable, "-m", "dexvitac_lib", "process", str(session), "--out", str(out), "--workers", str(workers)]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def run_process(session: Path, out: Path, timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(process_cmd(session, out), capture_output=True, text=True, env=env(), timeout=timeout_s)


def children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    from dexvitac_lib.safety import pid_alive

    return pid_alive(pid)


def dataset_files(out: Path) -> dict[str, bytes]:
    root = out / "lerobot"
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in VOLATILE}


def leftovers(out: Path) -> list[str]:
    """Partial / old export folders and lock files left in ``out``."""
    return sorted(p.name for p in out.iterdir() if ".partial-" in p.name or ".old-" in p.name or p.name.endswith(".lock"))


@dataclass
class KillResult:
    delay_s: float
    stage_dirs_at_kill: list[str]  # what ``out`` held when the kill came (no lock file: the run had ended)
    orphans: list[int]
    rerun: subprocess.CompletedProcess
    files: dict[str, bytes]
    leftovers: list[str]


def kill_and_rerun(session: Path, out: Path, delay_s: float, after: str | None = None) -> KillResult:
    """Kill ``process`` ``delay_s`` after ``out/<after>`` (a glob: a stage folder, the
    export's partial folder) appeared, or after its start when ``after`` is None."""
    proc = subprocess.Popen(process_cmd(session, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env())
    workers: set[int] = set()
    t_end = None if after else time.monotonic() + delay_s
    while proc.poll() is None and (t_end is None or time.monotonic() < t_end):
        workers.update(children(proc.pid))
        if t_end is None and out.exists() and any(out.glob(after)):
            t_end = time.monotonic() + delay_s
        time.sleep(0.02)
    workers.update(children(proc.pid))
    at_kill = sorted(p.name for p in out.iterdir()) if out.exists() else []
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    orphans = [w for w in workers if alive(w)]
    for w in orphans:  # never leave one behind, even when the test fails
        os.kill(w, signal.SIGKILL)
    rerun = run_process(session, out)
    files = dataset_files(out) if rerun.returncode == 0 else {}
    return KillResult(delay_s, at_kill, orphans, rerun, files, leftovers(out))
