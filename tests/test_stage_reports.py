"""Every stage reports with one shape: ``StageReport.failed[episode_id] = one-line reason``."""
from __future__ import annotations

import json

import pytest

from dataset_fixtures import make_session
from dexvitac_lib import pipeline
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.session import EpisodeRecord, load_session
from dexvitac_lib.reports import StageReport


def test_report_round_trip_and_checks():
    rep = StageReport("align", done=["a"], failed={"b": ["glove: dropout", "pose:\n gap"]}, summary={"method": "paper"},
                      details=[{"episode_id": "a"}, {"episode_id": "b"}])
    assert rep.failed == {"b": "glove: dropout; pose: gap"}  # one line, whatever the stage gave
    assert StageReport.from_json(rep.to_json()) == rep
    assert StageReport.from_json(rep.to_json(details=False)).details == []
    with pytest.raises(ConfigError, match="both done and failed"):
        StageReport("denoise", done=["a"], failed={"a": "x"})
    with pytest.raises(ConfigError, match="non-empty name"):
        StageReport("")
    # what markers and session_report.json held before this class
    old = StageReport.from_dict({"training_episodes": ["a"], "failed": {"b": ["r1", "r2"]}, "method": "offset",
                                 "episodes": [{"episode_id": "a"}]}, "align")
    assert (old.stage, old.done, old.failed, old.summary, old.details) == (
        "align", ["a"], {"b": "r1; r2"}, {"method": "offset"}, [{"episode_id": "a"}])


def test_a_failing_episode_in_every_stage_is_failed_with_a_reason(tmp_path, monkeypatch):
    from dexvitac_lib.process import denoise
    from dexvitac_lib.retarget import stage

    session = make_session(tmp_path / "session", episodes=3, duration_s=1.5, seed=7)
    ids = [r.episode_id for r in load_session(session).episodes]
    clean, bad_denoise, bad_retarget = ids
    sess = load_session(session)
    sess.add(EpisodeRecord("broken", "pipetting", "sim", "op", 0, 1, 1.0, "success", "broken"))  # no bag: align fails
    sess.save()

    real_denoise, real_retarget = denoise.denoise_aligned_dir, stage.retarget_episode

    def denoise_dir(aligned_dir, *a, **kw):
        if str(aligned_dir).endswith(bad_denoise):
            raise RecordingError(aligned_dir, "injected denoise fault")
        return real_denoise(aligned_dir, *a, **kw)

    def retarget_episode(aligned, *a, **kw):
        if str(aligned).endswith(bad_retarget):
            raise RecordingError(aligned, "injected retarget fault")
        return real_retarget(aligned, *a, **kw)

    monkeypatch.setattr(denoise, "denoise_aligned_dir", denoise_dir)  # workers=1: the jobs run in this process
    monkeypatch.setattr(stage, "retarget_episode", retarget_episode)
    out = tmp_path / "proc"
    res = pipeline.process(session, out, progress=False, config=pipeline.ProcessConfig(workers=1))
    reports = res["reports"]
    assert set(reports) == set(pipeline.STAGES)
    expected = {"align": {"broken": ""}, "denoise": {bad_denoise: "injected denoise fault"},
                "retarget": {bad_retarget: "injected retarget fault"},
                "export": {bad_denoise: "injected denoise fault", bad_retarget: "injected retarget fault"}}
    for name, rep in reports.items():
        assert isinstance(rep, StageReport) and rep.stage == name
        assert set(rep.failed) == set(expected[name]), (name, rep.failed)
        for episode, reason in rep.failed.items():  # the one shape: a non-empty one-line string
            assert isinstance(reason, str) and reason and "\n" not in reason and expected[name][episode] in reason
        assert not set(rep.done) & set(rep.failed)
        # the marker holds the same report (without the per-episode details)
        assert pipeline.read_marker(out / pipeline.STAGE_DIRS[name]).failed == rep.failed
    assert reports["export"].done == [clean] and res["episodes"] == 1
    assert reports["export"].failed[bad_denoise].startswith("denoised: ")  # which stage failed it
    assert set(res["excluded"]) == {"broken", bad_denoise, bad_retarget}
    # a rerun skips every stage and gives the same reports from the markers
    again = pipeline.process(session, out, progress=False, config=pipeline.ProcessConfig(workers=1))
    assert again["stages"] == dict.fromkeys(pipeline.STAGES, "skipped")
    assert {k: r.failed for k, r in again["reports"].items()} == {k: r.failed for k, r in reports.items()}
    assert again["excluded"] == res["excluded"]


def test_a_marker_of_before_stage_reports_is_read(tmp_path):
    d = tmp_path / "denoised"
    d.mkdir()
    (d / pipeline.MARKER_FILE).write_text(json.dumps({"stage": "denoise", "fingerprint": "x",
                                                      "summary": {"failed": {"e1": "ValueError: bad"}}}))
    assert pipeline.read_marker(d) == StageReport("denoise", failed={"e1": "ValueError: bad"})
    with pytest.raises(RecordingError, match="not complete"):
        pipeline.read_marker(tmp_path)


def test_cli_prints_each_failed_episode_on_one_line(tmp_path, capsys):
    from dexvitac_lib.__main__ import main

    session = make_session(tmp_path / "session", episodes=1, duration_s=1.5, seed=5)
    sess = load_session(session)
    (episode,) = [r.episode_id for r in sess.episodes]
    sess.add(EpisodeRecord("broken", "pipetting", "sim", "op", 0, 1, 1.0, "success", "broken"))
    sess.save()
    assert main(["align", str(session), "--out", str(tmp_path / "aligned"), "--workers", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "aligned 2 episodes (paper)" in out[0] and "1 pass the quality gate, 1 excluded" in out[0]
    assert len(out) == 2 and out[1].startswith("  excluded broken: ")
    assert main(["denoise", str(tmp_path / "aligned"), "--out", str(tmp_path / "denoised"), "--workers", "1"]) == 0
    assert capsys.readouterr().out.startswith(f"denoised 1 episodes -> {tmp_path / 'denoised'} (0 failed)")
    assert StageReport.from_json((tmp_path / "denoised" / "denoise_report.json").read_text()).done == [episode]
