"""Session folders: session.json schema, missing episodes, demos/hour."""
from __future__ import annotations

import json
import re
import shutil

import pytest

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.testing.synthetic import collect_synthetic
from dexvitac_lib.io.session import EpisodeRecord, Session, demos_per_hour, iter_episodes, load_session
from dexvitac_lib.io.streams import Episode

NS = 1_000_000_000
KEYS = ["episode_id", "task", "environment", "operator", "start_ns", "end_ns", "duration_s", "outcome", "path"]


def _rec(i, task, start_s, dur_s, outcome="success"):
    return EpisodeRecord(f"e{i}", task, "lab", "alice", int(start_s * NS), int((start_s + dur_s) * NS), dur_s, outcome, f"episodes/e{i}")


def test_save_and_load_keep_the_schema_and_extra_keys(tmp_path):
    s = Session.create(tmp_path / "s", extra={"rig": "sim", "notes": {"a": [1, 2]}})
    s.add(_rec(0, "pipetting", 0, 10))
    s.add(_rec(1, "erasing", 20, 5, "failure"))
    s.save()
    doc = json.loads((tmp_path / "s" / "session.json").read_text())
    assert list(doc) == ["episodes", "rig", "notes"]
    assert [list(e) for e in doc["episodes"]] == [KEYS, KEYS]
    assert doc["episodes"][1]["start_ns"] == 20 * NS and isinstance(doc["episodes"][1]["start_ns"], int)
    back = load_session(tmp_path / "s")
    assert back.episodes == s.episodes and back.extra == s.extra
    assert back.episode_dir(back.episodes[0]) == tmp_path / "s" / "episodes" / "e0"
    assert load_session(tmp_path / "s" / "session.json").episodes == s.episodes
    with pytest.raises(ConfigError, match="already in the session"):
        back.add(_rec(0, "pipetting", 50, 1))
    with pytest.raises(RecordingError, match="already exists"):
        Session.create(tmp_path / "s")


def test_record_validation():
    with pytest.raises(ConfigError, match="before start"):
        EpisodeRecord("x", "t", "e", "o", 10, 5, 0.0, "success", "x")
    with pytest.raises(ConfigError, match="relative"):
        EpisodeRecord("x", "t", "e", "o", 0, 5, 0.0, "success", "/abs/x")


def test_demos_per_hour_counts_resets_in_the_wall_time():
    s = Session("unused", [_rec(0, "fruit", 0, 30), _rec(1, "fruit", 60, 20), _rec(2, "insertion", 100, 40, "failure")])
    d = demos_per_hour(s)
    assert d["episodes"] == 3
    assert d["wall_s"] == pytest.approx(140.0)
    assert d["overall"] == pytest.approx(3 / 140 * 3600)
    assert d["per_task"]["fruit"]["mean_duration_s"] == pytest.approx(25.0)
    assert d["per_task"]["fruit"]["demos_per_hour"] == pytest.approx(2 / 80 * 3600)
    assert d["per_task"]["fruit"]["success_rate"] == 1.0
    assert d["per_task"]["insertion"]["success_rate"] == 0.0
    assert d["per_task"]["insertion"]["mean_duration_s"] == pytest.approx(40.0)


def test_a_missing_episode_is_an_error_and_the_others_still_load(tmp_path):
    session = collect_synthetic("insertion", 3, seed=1, out_dir=tmp_path / "s", duration_s=0.5)
    shutil.rmtree(session.episode_dir(session.episodes[1]))
    results = list(iter_episodes(load_session(tmp_path / "s")))
    assert [r.episode_id for r, _ in results] == ["insertion_0000", "insertion_0001", "insertion_0002"]
    assert isinstance(results[0][1], Episode) and isinstance(results[2][1], Episode)
    err = results[1][1]
    assert isinstance(err, RecordingError)
    assert "insertion_0001" in str(err) and "missing" in str(err)
    assert results[0][1].metadata["task"] == "insertion" and results[0][1].metadata["outcome"] == "unlabelled"
    assert set(results[2][1].streams) == {"tactile", "glove", "camera", "pose"}


def test_an_unreadable_episode_is_an_error_and_the_others_still_load(tmp_path):
    session = collect_synthetic("fruit", 2, seed=1, out_dir=tmp_path / "s", duration_s=0.3)
    bag = session.episode_dir(session.episodes[0])
    (bag / "metadata.yaml").unlink()
    (bag / "fruit_0000.mcap").write_bytes(b"not an mcap file at all")
    results = list(iter_episodes(session, ["pose"]))
    assert isinstance(results[0][1], RecordingError) and "not an MCAP file" in str(results[0][1])
    assert set(results[1][1].streams) == {"pose"}


def test_collect_synthetic_session_timing(tmp_path):
    s = collect_synthetic("pipetting", 2, seed=0, out_dir=tmp_path / "s", duration_s=1.0, reset_s=9.0)
    a, b = s.episodes
    assert a.duration_s == pytest.approx(1.0, abs=0.02)
    assert (b.start_ns - a.end_ns) / NS == pytest.approx(9.0, abs=0.002)  # + receive latency
    assert demos_per_hour(s)["overall"] == pytest.approx(2 / 11 * 3600, rel=0.01)


@pytest.mark.parametrize(
    "text,match",
    [
        (None, "no session.json"),
        ("{not json", "unreadable"),
        ('{"episodes": 3}', "episodes"),
    ],
)
def test_bad_session_json_is_a_clear_error(tmp_path, text, match):
    if text is not None:
        (tmp_path / "session.json").write_text(text)
    with pytest.raises(RecordingError, match=match) as err:
        load_session(tmp_path)
    assert "session.json" in str(err.value)


@pytest.mark.parametrize("text,key,match", [('{"episodes": [{"episode_id": "a"}]}', "a", r"episodes\[0\] lacks"),
                                            ('{"episodes": [7]}', "episodes[0]", "not an object")])
def test_a_bad_index_entry_is_refused_alone(tmp_path, text, key, match):
    (tmp_path / "session.json").write_text(text)
    s = load_session(tmp_path)
    assert s.episodes == [] and list(s.rejected) == [key]
    assert re.search(match, s.rejected[key])


def test_subset_session_copies_the_chosen_episodes_once(tmp_path):
    from dexvitac_lib.io.session import subset_session

    src = collect_synthetic("pipetting", 3, 0, tmp_path / "src", duration_s=0.5, camera_size=(32, 24))
    ids = [r.episode_id for r in src.episodes]
    sub = subset_session(src.root, tmp_path / "sub", [ids[2], ids[0]])
    assert [r.episode_id for r in sub.episodes] == [ids[0], ids[2]]  # in the source's order
    assert load_session(tmp_path / "sub").episodes == sub.episodes and sub.extra == src.extra
    for r in sub.episodes:  # whole bag folders, file times kept
        a, b = src.episode_dir(r), sub.episode_dir(r)
        files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
        assert files and files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
        assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
        assert all((a / f).stat().st_mtime_ns == (b / f).stat().st_mtime_ns for f in files)
    stamp = (tmp_path / "sub" / "session.json").stat().st_mtime_ns
    assert subset_session(src.root, tmp_path / "sub", [ids[0], ids[2]]).episodes == sub.episodes
    assert (tmp_path / "sub" / "session.json").stat().st_mtime_ns == stamp  # nothing rewritten
    with pytest.raises(ConfigError, match="other episodes"):
        subset_session(src.root, tmp_path / "sub", [ids[1]])
    with pytest.raises(ConfigError, match="no episode"):
        subset_session(src.root, tmp_path / "other", ["nope"])
    with pytest.raises(ConfigError, match="inside the session"):
        subset_session(src.root, src.root / "sub", ids[:1])
