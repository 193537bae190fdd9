"""Output-folder safety: a command removes or replaces only what it created.

* :func:`check_disjoint` refuses an output folder that is, contains or lies inside an
  input folder (symlinks resolved), so that redoing a stage can never reach the input.
* :func:`claim_folder` / :func:`remove_owned`: every folder a stage writes gets an
  ownership marker (``OWNER_FILE``) before anything else goes in; a folder is removed
  only when it carries that marker for the same stage (or another proof that the stage
  wrote it: a dataset export is known by its own provenance file, so the dataset's file
  list stays LeRobot's). Anything else in its place is refused with a clear error, never
  deleted.
* :class:`OutputLock`: one run at a time per output folder. The lock file holds the pid
  of its holder; a lock whose process is dead (``kill -9``, power loss) is taken over.
* :func:`clean_partials`: the ``.<name>.partial-<pid>`` / ``.<name>.old-<pid>`` folders
  an export killed half-way leaves beside its target, removed once their pid is dead.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from dexvitac_lib.errors import ConfigError

OWNER_FILE = ".dexvitac_owner.json"
LOCK_FILE = ".dexvitac.lock"
_PARTIAL = re.compile(r"^\.(?P<name>.+)\.(?:partial|old)-(?P<pid>\d+)$")


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_disjoint(inputs: list[str | Path], out: str | Path, what: str = "output folder",
                   input_what: str = "input") -> None:
    """Raise ConfigError when ``out`` is an input, lies inside one or contains one
    (paths resolved, symlinks followed)."""
    o = Path(out).resolve()
    for inp in inputs:
        i = Path(inp).resolve()
        if _inside(o, i):
            raise ConfigError(f"{what} {out} lies inside the {input_what} {inp} (resolved: {o} in {i}): choose another place")
        if _inside(i, o):
            raise ConfigError(f"the {input_what} {inp} lies inside the {what} {out} (resolved: {i} in {o}); "
                              "a rerun could delete it: choose another place")


def _owner(folder: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((folder / OWNER_FILE).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def is_owned(folder: str | Path, stage: str) -> bool:
    """True when ``folder`` carries the ownership marker of ``stage``."""
    doc = _owner(Path(folder))
    return doc is not None and doc.get("stage") == stage


def claim_folder(folder: str | Path, stage: str) -> Path:
    """Create ``folder`` (must not exist) with the ownership marker of ``stage`` in it."""
    folder = Path(folder)
    folder.mkdir(parents=True)
    (folder / OWNER_FILE).write_text(json.dumps({"stage": stage, "created_by": "dexvitac_lib"}) + "\n")
    return folder


def check_owned(folder: str | Path, stage: str, proof: Callable[[Path], bool] | None = None) -> bool:
    """False when ``folder`` does not exist; True when it exists and was created by ``stage``.

    Ownership is the marker of ``stage`` in the folder, or ``proof(folder)`` (a file only
    that stage writes: a completion marker of a folder written before ownership markers
    existed, a dataset's own provenance file).

    Raises:
        ConfigError: the folder (or a symlink in its place) exists without proof of ``stage``.
    """
    folder = Path(folder)
    if not folder.exists() and not folder.is_symlink():
        return False
    real_dir = folder.is_dir() and not folder.is_symlink()
    if not (real_dir and (is_owned(folder, stage) or (proof is not None and proof(folder)))):
        raise ConfigError(f"{folder} exists but was not created by the '{stage}' stage (no {OWNER_FILE}); "
                          "refusing to delete it: move it away or choose another output folder")
    return True


def json_field_is(relative: str, key: str, value: Any) -> Callable[[Path], bool]:
    """A ``proof`` for :func:`check_owned`: ``folder/relative`` is a JSON object whose
    ``key`` equals ``value``."""
    def proof(folder: Path) -> bool:
        f = folder / relative
        try:
            doc = json.loads(f.read_text()) if f.is_file() else None
        except (OSError, ValueError):
            return False
        return isinstance(doc, dict) and doc.get(key) == value
    return proof


def remove_owned(folder: str | Path, stage: str, proof: Callable[[Path], bool] | None = None) -> None:
    """Remove ``folder`` if it exists and was created by ``stage`` (:func:`check_owned`);
    refuse (ConfigError) if it exists otherwise."""
    if check_owned(folder, stage, proof):
        shutil.rmtree(folder)


def pid_alive(pid: int) -> bool:
    """True when a process with this pid exists (zombies count as dead)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (killed, not yet reaped) holds nothing
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except (OSError, IndexError):
        return True


class OutputLock:
    """An exclusive lock on an output folder for the duration of a ``with`` block.

    The lock file ``folder/LOCK_FILE`` is created with O_EXCL and holds the holder's pid.
    A lock held by a live process raises ConfigError naming that pid; one left by a dead
    process is taken over (the takeover is itself atomic: the stale file is renamed away
    first, so two runs cannot both take it over).
    """

    def __init__(self, folder: str | Path, what: str = "process"):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.what = what
        self.took_over: int | None = None

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as fh:
            fh.write(json.dumps({"pid": os.getpid(), "command": self.what, "since": time.time()}) + "\n")
        return True

    def __enter__(self) -> "OutputLock":
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            if self._create():
                return self
            try:
                pid = int(json.loads(self.path.read_text()).get("pid", -1))
            except FileNotFoundError:
                continue  # released meanwhile: try again
            except (OSError, ValueError, AttributeError, TypeError):
                pid = -1  # a torn lock file: its writer died while writing it
            if pid_alive(pid) and pid != os.getpid():
                raise ConfigError(f"{self.folder} is in use by another '{self.what}' run (pid {pid}; lock {self.path}): "
                                  "wait for it to finish, or choose another output folder")
            stale = self.path.with_name(f"{LOCK_FILE}.stale-{os.getpid()}")
            try:
                os.rename(self.path, stale)
            except FileNotFoundError:
                continue  # another run took it over first
            stale.unlink()
            self.took_over = pid
        raise ConfigError(f"could not take the lock {self.path}: other runs keep taking it")

    def __exit__(self, *exc) -> None:
        try:
            if int(json.loads(self.path.read_text()).get("pid", -1)) == os.getpid():
                self.path.unlink()
        except (OSError, ValueError):
            pass


def clean_partials(folder: str | Path, name: str) -> list[Path]:
    """Remove the ``.<name>.partial-<pid>`` and ``.<name>.old-<pid>`` folders an
    interrupted export of ``folder/<name>`` left whose pid is dead; returns what was removed."""
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for p in sorted(folder.iterdir()):
        m = _PARTIAL.match(p.name)
        if m and m["name"] == name and p.is_dir() and not p.is_symlink() and not pid_alive(int(m["pid"])):
            try:
                shutil.rmtree(p)
            except OSError as exc:
                if exc.errno != errno.ENOENT:
                    raise
            removed.append(p)
    return removed
