"""Aligned-episode files: the table and report one alignment writes, and their reader."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any
import pandas as pd
from dexvitac_lib.errors import RecordingError


ALIGNED_FILE = "aligned.parquet"


REPORT_FILE = "sync_report.json"


def read_aligned(aligned_dir: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """(aligned table, sync report) of one aligned episode directory."""
    d = Path(aligned_dir)
    try:
        return pd.read_parquet(d / ALIGNED_FILE), json.loads((d / REPORT_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(d, f"aligned episode unreadable ({exc.__class__.__name__}: {exc})") from None
