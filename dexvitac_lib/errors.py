"""Exceptions that name the file, the stream and what is wrong.

Every stage raises these (never a bare library traceback) so a researcher reading the
message knows which recording to look at and why.
"""
from __future__ import annotations

from pathlib import Path


class DexViTacError(Exception):
    """Base class for all errors raised by dexvitac_lib."""


class RecordingError(DexViTacError):
    """A recording (bag, session index, sidecar) cannot be read as the contract says.

    Args:
        path: the file or directory at fault.
        problem: what is wrong, in plain words.
        stream: the stream concerned, if any.
    """

    def __init__(self, path: str | Path, problem: str, stream: str | None = None):
        self.path = Path(path)
        self.stream = stream
        self.problem = problem
        where = f"{self.path}" + (f" [stream '{stream}']" if stream else "")
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # rebuilt from its parts, so it crosses a process (a pool or Ray worker) intact
        return self.__class__, (self.path, self.problem, self.stream)


class ConfigError(DexViTacError, ValueError):
    """A configuration value is out of range or inconsistent."""
