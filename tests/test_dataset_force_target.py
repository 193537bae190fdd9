"""The export's second action layout (issue #12): ``action`` + ``action.force_target`` (the
human's per-pad force from the denoised tactile), listed in meta/info.json."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq

from dataset_fixtures import make_processed
from dexvitac_lib.dataset import export as dx
from dexvitac_lib.process import denoise


def test_force_target_layout_in_the_export(tmp_path):
    proc = make_processed(tmp_path / "proc", episodes=1)
    info = dx.export_lerobot(proc, tmp_path / "ds")
    assert info["dexvitac_action_layouts"] == {"position": ["action"], "force_target": ["action", "action.force_target"]}
    feat = info["features"]["action.force_target"]
    assert feat["shape"] == [5] and feat["names"] == list(dx.FORCE_TARGET_COLUMNS)
    on_disk = json.loads((tmp_path / "ds" / dx.INFO_PATH).read_text())
    assert on_disk["dexvitac_action_layouts"] == info["dexvitac_action_layouts"]
    table = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet").to_pandas()
    ft = np.stack(table["action.force_target"].to_numpy())
    episode = sorted(p.name for p in (proc / "denoised").iterdir() if p.is_dir())[0]
    human = denoise.read_denoised(proc / "denoised" / episode)["force"].sum(axis=(2, 3))
    np.testing.assert_allclose(ft, human, rtol=1e-5, atol=1e-6)
    assert (ft >= 0).all()
