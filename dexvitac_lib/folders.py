"""What kind of folder a path is, so every command refuses the wrong input in one line.

The stages read and write these folders (names of the files that identify them):

    session     session.json + one bag directory per episode (``collect``, a real rig)
    episode     one bag directory (``metadata.yaml`` and/or ``*.mcap`` / ``*.db3``)
    aligned     session_report.json + <episode_id>/aligned.parquet (``align``)
    denoised    <episode_id>/denoised.npz (``denoise``)
    retargeted  <episode_id>/retargeted.parquet (``retarget``)
    processed   process.json and/or aligned/ (``process``: the stage folders + lerobot/)
    dataset     meta/info.json (a LeRobotDataset export)

:func:`expect_folder` raises :class:`~dexvitac_lib.errors.RecordingError` naming the path,
what it is and what was expected; the CLI prints it as one line and exits with status 2.
"""
from __future__ import annotations

from pathlib import Path

from dexvitac_lib.errors import RecordingError

KINDS = ("session", "episode", "aligned", "denoised", "retargeted", "processed", "dataset")

_EXPECTED = {
    "session": "a session folder (with session.json, as collect writes it)",
    "episode": "an episode bag directory (metadata.yaml / .mcap)",
    "aligned": "an aligned folder (with session_report.json, as align writes it)",
    "denoised": "a denoised folder (<episode_id>/denoised.npz, as denoise writes it)",
    "retargeted": "a retargeted folder (<episode_id>/retargeted.parquet, as retarget writes it)",
    "processed": "a processed folder (with process.json and aligned/, as process writes it)",
    "dataset": "a dataset export (with meta/info.json)",
}
_NAMES = {"session": "a raw session folder", "episode": "an episode bag directory", "aligned": "an aligned folder",
          "denoised": "a denoised folder", "retargeted": "a retargeted folder", "processed": "a processed folder",
          "dataset": "a dataset export"}


def _any_child_has(path: Path, name: str) -> bool:
    return any((c / name).is_file() for c in path.iterdir() if c.is_dir())


def folder_kind(path: str | Path) -> str | None:
    """The kind of folder ``path`` is (one of :data:`KINDS`), or None when it is none of them."""
    path = Path(path)
    if not path.is_dir():
        return None
    if (path / "session.json").is_file():
        return "session"
    if (path / "meta" / "info.json").is_file():
        return "dataset"
    if (path / "process.json").is_file() or (path / "aligned" / "session_report.json").is_file():
        return "processed"
    if (path / "session_report.json").is_file():
        return "aligned"
    if (path / "metadata.yaml").is_file() or any(path.glob("*.mcap")) or any(path.glob("*.db3")):
        return "episode"
    if _any_child_has(path, "denoised.npz"):
        return "denoised"
    if _any_child_has(path, "retargeted.parquet"):
        return "retargeted"
    return None


def expect_folder(path: str | Path, *kinds: str) -> str:
    """Check that ``path`` is a folder of one of ``kinds``; returns its kind.

    Raises:
        RecordingError: naming the path, what it is (missing, a file, empty, another
        kind) and what was expected.
    """
    path = Path(path)
    expected = " or ".join(_EXPECTED[k] for k in kinds)
    if not path.exists():
        raise RecordingError(path, f"does not exist; expected {expected}")
    if not path.is_dir():
        raise RecordingError(path, f"is a file, not a folder; expected {expected}")
    kind = folder_kind(path)
    if kind in kinds:
        return kind
    if not any(path.iterdir()):
        raise RecordingError(path, f"is an empty folder; expected {expected}")
    what = _NAMES[kind] if kind else "none of the folders the stages write"
    raise RecordingError(path, f"is {what}; expected {expected}")


def expect_new_folder(path: str | Path) -> None:
    """Check that ``path`` can become a new session: absent, or an empty folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RecordingError(path, "is a file; expected a new folder for the session")
    if path.is_dir() and any(path.iterdir()):
        kind = folder_kind(path)
        what = f"is {_NAMES[kind]}" if kind else "is a folder that is not empty"
        raise RecordingError(path, f"{what}; expected a new (or empty) folder for the session")
