"""The `process` main job: all four stages, skipping complete ones, redoing incomplete ones."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dataset_fixtures import make_session
from dexvitac_lib.dataset import loader as dl
from dexvitac_lib import pipeline
from dexvitac_lib.errors import ConfigError


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return make_session(tmp_path_factory.mktemp("pipe") / "session", episodes=2, duration_s=1.5, seed=5)


def _cfg(**kw) -> pipeline.ProcessConfig:
    return pipeline.ProcessConfig(workers=1, **kw)


def _mtimes(folder):
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def test_process_runs_every_stage_then_skips_them(session, tmp_path):
    out = tmp_path / "proc"
    res = pipeline.process(session, out, progress=False, config=_cfg())
    assert res["stages"] == dict.fromkeys(pipeline.STAGES, "ran")
    for stage in pipeline.STAGES:
        assert (out / pipeline.STAGE_DIRS[stage] / pipeline.MARKER_FILE).exists()
    ds = dl.ChunkDataset(res["dataset"], dl.LoaderConfig(horizon=5, split="all", normalize=False))
    info = dl.read_info(res["dataset"])
    assert info["total_episodes"] == res["episodes"] == 2 and len(ds) == res["frames"] == info["total_frames"]
    assert info["robot_type"] == "inspire_xarm6"
    item = ds[0]
    assert np.isfinite(item["action"].numpy()).all() and item["observation.state"].shape == (12,)
    # the exported actions are the retargeting stage's own output
    import pandas as pd

    ep0 = json.loads((out / "lerobot/meta/dexvitac.json").read_text())["episodes"][0]["episode_id"]
    rt = pd.read_parquet(out / "retargeted" / ep0 / "retargeted.parquet")
    assert np.allclose(item["action"][0, :3].numpy(), rt[["ee_x", "ee_y", "ee_z"]].iloc[0], atol=1e-6)

    before = _mtimes(out)
    again = pipeline.process(session, out, progress=False, config=_cfg())
    assert again["stages"] == dict.fromkeys(pipeline.STAGES, "skipped")
    assert _mtimes(out) == before  # nothing rewritten
    assert again["frames"] == res["frames"]


def test_incomplete_or_stale_stages_are_redone(session, tmp_path):
    out = tmp_path / "proc"
    pipeline.process(session, out, progress=False, config=_cfg())
    # an interrupted denoise: no marker, a half-written file
    (out / "denoised" / pipeline.MARKER_FILE).unlink()
    (out / "denoised" / "half_written.tmp").write_text("x")
    res = pipeline.process(session, out, progress=False, config=_cfg())
    # the retargeting reads the denoised tactile (contact-aware F_R): it is redone with it
    assert res["stages"] == {"align": "skipped", "denoise": "ran", "retarget": "ran", "export": "ran"}
    assert not (out / "denoised" / "half_written.tmp").exists()
    # a changed setting redoes that stage and what reads it
    res = pipeline.process(session, out, progress=False, config=_cfg(method="offset"))
    assert res["stages"] == dict.fromkeys(pipeline.STAGES, "ran")
    # a marker whose fingerprint no longer matches the inputs (a file changed under it)
    rep = out / "aligned" / "session_report.json"
    rep.write_text(rep.read_text() + " ")
    res = pipeline.process(session, out, progress=False, config=_cfg(method="offset"))
    assert res["stages"]["align"] == "skipped" and res["stages"]["denoise"] == "ran"
    assert dl.read_info(out / "lerobot")["total_episodes"] == 2


def test_process_cli_and_bad_input(session, tmp_path, capsys):
    from dexvitac_lib.__main__ import main

    out = tmp_path / "cli"
    assert main(["process", str(session), "--out", str(out), "--workers", "1"]) == 0
    assert "export ran" in capsys.readouterr().out
    assert main(["process", str(session), "--out", str(out), "--workers", "1"]) == 0
    assert "export skipped" in capsys.readouterr().out
    assert main(["process", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "session.json" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="inside the session"):
        pipeline.process(session, session / "proc", progress=False, config=_cfg())
    with pytest.raises(ConfigError, match="unknown robot"):
        pipeline.ProcessConfig(robot="no_such_robot")
    shutil.rmtree(out)


def test_changed_stage_config_or_code_redoes_the_stage(session, tmp_path, monkeypatch):
    from dexvitac_lib.process.denoise import DenoiseConfig

    out = tmp_path / "proc"
    pipeline.process(session, out, progress=False, config=_cfg())
    # a changed field of a stage's own config (not only method / variant / robot)
    res = pipeline.process(session, out, progress=False, config=_cfg(denoise=DenoiseConfig(k_sigma=3.0)))
    # the retargeting reads the denoised tactile (contact-aware F_R): it is redone with it
    assert res["stages"] == {"align": "skipped", "denoise": "ran", "retarget": "ran", "export": "ran"}
    # changed code of a stage (here: its code hash, as an edit of any module it imports gives)
    real = pipeline.code_hash
    monkeypatch.setattr(pipeline, "code_hash", lambda m: real(m) + ("x" if m == pipeline.STAGE_MODULES["retarget"] else ""))
    res = pipeline.process(session, out, progress=False, config=_cfg(denoise=DenoiseConfig(k_sigma=3.0)))
    assert res["stages"] == {"align": "skipped", "denoise": "skipped", "retarget": "ran", "export": "ran"}


def test_code_hash_follows_imports_transitively(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from . import b  # an import inside a function counts\n    return b\n")
    (pkg / "b.py").write_text("from pkg.c import X\n")
    (pkg / "c.py").write_text("X = 1\n")
    (pkg / "d.py").write_text("Y = 1\n")
    before = pipeline.code_hash("pkg.a", pkg)
    (pkg / "d.py").write_text("Y = 2\n")  # not imported by a: no change
    pipeline.code_hash.cache_clear()
    assert pipeline.code_hash("pkg.a", pkg) == before
    (pkg / "c.py").write_text("X = 2\n")  # imported by b, imported by a
    pipeline.code_hash.cache_clear()
    assert pipeline.code_hash("pkg.a", pkg) != before
    pipeline.code_hash.cache_clear()
