"""The processed folder: process.json and the stage folders (aligned/, denoised/, retargeted/, lerobot/)."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from dexvitac_lib.errors import RecordingError


POINTER_FILE = "process.json"


STAGE_DIRS = {"align": "aligned", "denoise": "denoised", "retarget": "retargeted", "export": "lerobot"}


# =========================================================================== inputs
@dataclass
class ProcessedLayout:
    """Where a processed folder keeps its stages (see the module doc)."""

    root: Path
    session_dir: Path
    aligned: Path
    denoised: Path
    retargeted: Path
    robot: str | None = None

    @property
    def inputs(self) -> tuple[Path, ...]:
        """The folders an export reads."""
        return (self.session_dir, self.aligned, self.denoised, self.retargeted)


def processed_layout(root: str | Path) -> ProcessedLayout:
    """Locate the stage folders and the session of a processed folder.

    The session comes from ``process.json`` (``session_dir``, relative to the processed
    folder or absolute), else from the alignment's session report; the robot from
    ``process.json``'s ``robot``.
    """
    from dexvitac_lib.process import sync

    root = Path(root)
    if not root.is_dir():
        raise RecordingError(root, "processed folder not found")
    aligned = root / STAGE_DIRS["align"]
    session_dir = robot = None
    pointer = root / POINTER_FILE
    if pointer.exists():
        try:
            doc = json.loads(pointer.read_text())
        except (OSError, ValueError) as exc:
            raise RecordingError(pointer, f"unreadable ({exc})") from None
        session_dir, robot = doc.get("session_dir"), doc.get("robot")
    if session_dir is None and (aligned / sync.SESSION_REPORT_FILE).exists():
        session_dir = sync.read_session_report(aligned).summary.get("session_dir")
    if session_dir is None:
        raise RecordingError(root, f"no {POINTER_FILE} and no alignment session report: which session was processed?")
    session_path = Path(session_dir)
    if not session_path.is_absolute():
        session_path = root / session_path
    return ProcessedLayout(root, session_path, aligned, root / STAGE_DIRS["denoise"], root / STAGE_DIRS["retarget"], robot)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RecordingError(path, "missing") from None
    except (OSError, ValueError) as exc:
        raise RecordingError(path, f"unreadable ({exc})") from None
