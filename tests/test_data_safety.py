"""Data safety (issue #10): nothing a command did not create is deleted or overwritten;
the session index is validated entry by entry; file-system oddities are clear errors;
the reader cross-checks the file's summary, chunk index and metadata.yaml against its data.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fuzz_mutations import ODD_FILES, layout, make_odd_file, same_episode, time_limit
from dexvitac_lib.io import bag
from dexvitac_lib.process import quality
from dexvitac_lib import safety
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.pipeline import process
from dexvitac_lib.io.session import Session, load_session

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
EPISODE = "fruit_0000"


def _session(root: Path, ids=(EPISODE,), edit=None) -> Path:
    """A copy of data/sample holding only ``ids`` (bags without the truth sidecars)."""
    doc = json.loads((SAMPLE / "session.json").read_text())
    doc["episodes"] = [e for e in doc["episodes"] if e["episode_id"] in ids]
    for e in doc["episodes"]:
        shutil.copytree(SAMPLE / e["path"], root / e["path"], ignore=shutil.ignore_patterns("truth.parquet", "*.npz"))
    if edit:
        edit(doc)
    (root / "session.json").write_text(json.dumps(doc))
    return root


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _bag_copy(tmp_path: Path, name: str = EPISODE) -> Path:
    out = tmp_path / name
    shutil.copytree(SAMPLE / name, out, ignore=shutil.ignore_patterns("truth.parquet", "*.npz"))
    return out


@pytest.fixture(scope="module")
def baseline():
    return bag.read_episode(SAMPLE / EPISODE)


# =============================================================== 1. nothing deleted that is not ours
@pytest.mark.parametrize("name", ["aligned", "retargeted", "lerobot", "anything"])
def test_process_refuses_a_session_inside_its_output(tmp_path, name):
    """``process parent/aligned --out parent`` deleted the input session."""
    session = _session(tmp_path / "parent" / name)
    before = _tree(session)
    with pytest.raises(ConfigError, match="lies inside the output folder"):
        process(session, tmp_path / "parent", progress=False)
    assert _tree(session) == before


def test_process_resolves_symlinks_before_comparing(tmp_path):
    session = _session(tmp_path / "parent" / "aligned")
    (tmp_path / "link").symlink_to(tmp_path / "parent", target_is_directory=True)
    with pytest.raises(ConfigError, match="lies inside"):
        process(session, tmp_path / "link", progress=False)
    with pytest.raises(ConfigError, match="lies inside the session"):
        process(tmp_path / "link" / "aligned", session / "out", progress=False)
    assert (session / EPISODE / f"{EPISODE}.mcap").is_file()


def test_a_stage_folder_without_the_ownership_marker_is_never_removed(tmp_path):
    session = _session(tmp_path / "session")
    out = tmp_path / "out"
    (out / "aligned").mkdir(parents=True)
    (out / "aligned" / "precious.txt").write_text("not made by process")
    with pytest.raises(ConfigError, match="was not created by the 'align' stage"):
        process(session, out, progress=False)
    assert (out / "aligned" / "precious.txt").read_text() == "not made by process"


def test_remove_owned_removes_only_marked_folders(tmp_path):
    safety.claim_folder(tmp_path / "mine", "denoise")
    (tmp_path / "mine" / "x.parquet").write_bytes(b"1")
    (tmp_path / "other").mkdir()
    with pytest.raises(ConfigError):
        safety.remove_owned(tmp_path / "mine", "align")  # another stage's folder
    with pytest.raises(ConfigError):
        safety.remove_owned(tmp_path / "other", "denoise")
    (tmp_path / "link").symlink_to(tmp_path / "mine", target_is_directory=True)
    with pytest.raises(ConfigError):
        safety.remove_owned(tmp_path / "link", "denoise")  # never through a symlink
    safety.remove_owned(tmp_path / "mine", "denoise")
    assert not (tmp_path / "mine").exists() and (tmp_path / "other").is_dir()


def test_export_overwrite_refuses_a_folder_that_is_not_an_export(tmp_path):
    from dataset_fixtures import make_processed

    from dexvitac_lib.dataset.export import export_lerobot, is_export

    proc = make_processed(tmp_path / "p", episodes=1)
    target = tmp_path / "not_a_dataset"
    target.mkdir()
    (target / "thesis.tex").write_text("x")
    with pytest.raises(ConfigError, match="not created by the 'export' stage"):
        export_lerobot(proc, target, overwrite=True)
    assert (target / "thesis.tex").read_text() == "x"
    export_lerobot(proc, tmp_path / "ds")
    assert is_export(tmp_path / "ds") and safety.check_owned(tmp_path / "ds", "export", is_export)
    export_lerobot(proc, tmp_path / "ds", overwrite=True)  # its own export: replaced


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_held_lock_refuses_a_second_run_clearly(tmp_path):
    session = _session(tmp_path / "session")
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / safety.LOCK_FILE).write_text(json.dumps({"pid": holder.pid}))
        with pytest.raises(ConfigError, match=rf"in use by another 'process' run \(pid {holder.pid}"):
            process(session, out, progress=False)
        assert sorted(p.name for p in out.iterdir()) == [safety.LOCK_FILE]  # nothing written
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    dead = _dead_pid()
    (tmp_path / safety.LOCK_FILE).write_text(json.dumps({"pid": dead}))
    with safety.OutputLock(tmp_path) as lock:
        assert lock.took_over == dead
        assert json.loads((tmp_path / safety.LOCK_FILE).read_text())["pid"] == os.getpid()
    assert not (tmp_path / safety.LOCK_FILE).exists()


def test_a_second_holder_in_another_process_is_refused(tmp_path):
    code = "from dexvitac_lib.safety import OutputLock\nwith OutputLock(%r): pass" % str(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    with safety.OutputLock(tmp_path):
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert res.returncode != 0 and f"in use by another 'process' run (pid {os.getpid()}" in res.stderr


def test_partial_exports_of_dead_runs_are_cleaned(tmp_path):
    dead = _dead_pid()
    for name in (f".lerobot.partial-{dead}", f".lerobot.old-{dead}", f".lerobot.partial-{os.getpid()}",
                 f".other.partial-{dead}"):
        (tmp_path / name).mkdir()
    removed = safety.clean_partials(tmp_path, "lerobot")
    assert sorted(p.name for p in removed) == [f".lerobot.old-{dead}", f".lerobot.partial-{dead}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".lerobot.partial-{os.getpid()}", f".other.partial-{dead}"]


def test_pool_workers_die_with_their_parent(tmp_path):
    """A kill -9 of a run used to leave its 2 workers alive (134-246 MB each)."""
    script = textwrap.dedent(f"""
        import os, time
        from dexvitac_lib.parallel import map_episodes

        def job(i):
            open(os.path.join({str(tmp_path)!r}, f"worker-{{os.getpid()}}"), "w").close()
            time.sleep(120)

        if __name__ == "__main__":
            map_episodes(job, [0, 1], workers=2, desc="x", progress=False)
    """)
    (tmp_path / "run.py").write_text(script)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    parent = subprocess.Popen([sys.executable, str(tmp_path / "run.py")], env=env, cwd=tmp_path)
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("worker-*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
    assert len(workers) == 2
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while any(safety.pid_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [w for w in workers if safety.pid_alive(w)]
    for w in alive:  # leave no orphan even when the test fails
        os.kill(w, signal.SIGKILL)
    assert not alive


# =============================================================== 2. validated session index
IDS = [e["episode_id"] for e in json.loads((SAMPLE / "session.json").read_text())["episodes"][:4]]


def _index(tmp_path, edit) -> Session:
    root = tmp_path / "s"
    root.mkdir()
    doc = json.loads((SAMPLE / "session.json").read_text())
    doc["episodes"] = doc["episodes"][:4]
    for e in doc["episodes"]:
        (root / e["path"]).mkdir()
    edit(doc["episodes"], root)
    (root / "session.json").write_text(json.dumps(doc))
    return load_session(root)


def test_an_escaping_episode_id_is_refused_alone(tmp_path):
    s = _index(tmp_path, lambda eps, root: eps[1].update(episode_id="../../escaped_x"))
    assert [e.episode_id for e in s.episodes] == [IDS[0], IDS[2], IDS[3]]
    assert "not a safe id" in s.rejected["episodes[1]"]


def test_duplicate_ids_are_all_refused_with_their_reason(tmp_path):
    s = _index(tmp_path, lambda eps, root: eps[2].update(episode_id=eps[0]["episode_id"]))
    assert [e.episode_id for e in s.episodes] == [IDS[1], IDS[3]]
    assert all("used by 2 entries" in v for v in s.rejected.values()) and len(s.rejected) == 2


def test_a_path_leaving_the_session_is_refused_alone(tmp_path):
    """A ../.. path to another session's bag was exported under the wrong name."""
    (tmp_path / "other" / "fruit_0000").mkdir(parents=True)

    def edit(eps, root):
        eps[3]["path"] = "../other/fruit_0000"
        (root / "ln").symlink_to(tmp_path / "other", target_is_directory=True)
        eps[2]["path"] = "ln/fruit_0000"
    s = _index(tmp_path, edit)
    assert [e.episode_id for e in s.episodes] == IDS[:2]
    assert all("leads outside the session folder" in v for v in s.rejected.values())


def test_an_absolute_path_refuses_only_its_entry(tmp_path):
    s = _index(tmp_path, lambda eps, root: eps[0].update(path=str(root / eps[0]["path"])))
    assert len(s.episodes) == 3 and "relative" in s.rejected[IDS[0]]


@pytest.mark.parametrize("key,value,match", [("task", "../x", "task"), ("operator", "a/b", "operator"),
                                             ("duration_s", float("nan"), "finite"), ("start_ns", True, "numbers")])
def test_labels_and_numbers_are_validated_per_entry(tmp_path, key, value, match):
    s = _index(tmp_path, lambda eps, root: eps[0].update({key: value}))
    assert len(s.episodes) == 3 and match in s.rejected[IDS[0]]


def test_process_refuses_a_bad_index_before_any_stage_runs(tmp_path):
    """A task named ../x was refused only after every stage ran."""
    session = _session(tmp_path / "session", edit=lambda d: d["episodes"][0].update(task="../x"))
    with pytest.raises(RecordingError, match="no valid episode.*task '../x' is not a safe name"):
        process(session, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_align_reports_refused_entries_beside_the_others(tmp_path):
    from dexvitac_lib.process.sync import align_session

    def edit(d):
        d["episodes"].append({**d["episodes"][0], "episode_id": "../../escaped_x"})
    session = _session(tmp_path / "session", edit=edit)
    rep = align_session(session, tmp_path / "aligned", workers=1, progress=False)
    assert "not a safe id" in rep.failed["episodes[1]"]
    assert [r["episode_id"] for r in rep.details] == [EPISODE]
    assert not (tmp_path / "escaped_x").exists()


# =============================================================== 3. file-system oddities
@pytest.mark.parametrize("kind", ODD_FILES)
def test_file_system_oddities_are_clear_errors_never_a_hang(tmp_path, kind):
    b = _bag_copy(tmp_path)
    f = b / f"{EPISODE}.mcap"
    make_odd_file(f, kind)
    with time_limit(20), pytest.raises(RecordingError) as err:
        bag.read_episode(b)
    assert f.name in str(err.value)


def test_a_metadata_yaml_fifo_is_ignored_not_opened(tmp_path, baseline):
    b = _bag_copy(tmp_path)
    (b / "metadata.yaml").unlink()
    os.mkfifo(b / "metadata.yaml")
    with time_limit(20):
        ep = bag.read_episode(b)
    assert same_episode(ep, baseline) and ep.metadata["recovered"] and "FIFO" in ep.metadata["recovery"][0]


def test_info_never_prints_a_traceback(tmp_path, capsys):
    from dexvitac_lib.__main__ import main

    b = _bag_copy(tmp_path)
    (b / f"{EPISODE}.mcap").unlink()
    (b / f"{EPISODE}.mcap").mkdir()
    assert main(["info", str(b)]) == 2
    assert "is a directory" in capsys.readouterr().err
    (tmp_path / "dangling").symlink_to("nowhere")
    assert main(["info", str(tmp_path / "dangling")]) == 2
    session = _session(tmp_path / "nan", ids=(EPISODE, "fruit_0001"),
                       edit=lambda d: d["episodes"][1].update(duration_s=float("nan")))
    assert main(["info", str(session)]) == 0
    out = capsys.readouterr().out
    assert "refused by the session index" in out and "duration_s nan" in out


# =============================================================== 4. cross-checked reading
def _records(data: bytes, op: int) -> list[int]:
    """Offsets of the top-level records with opcode ``op`` (the fuzzer's own MCAP walk)."""
    return [off for off, _ in layout(data).of(op)]


def _edit_mcap(b: Path, fn) -> None:
    f = b / f"{b.name}.mcap"
    data = bytearray(f.read_bytes())
    fn(data)
    f.write_bytes(bytes(data))


def _edit_meta(b: Path, fn) -> None:
    doc = yaml.safe_load((b / "metadata.yaml").read_text())
    fn(doc["rosbag2_bagfile_information"])
    (b / "metadata.yaml").write_text(yaml.safe_dump(doc))


def _gate(ep, **kw):
    return quality.check_episode(ep, quality.QualityConfig(**kw))


def test_a_flipped_chunk_index_time_loses_nothing_and_is_named(tmp_path, baseline):
    """It dropped whole chunks (camera 749 -> 719 messages)."""
    b = _bag_copy(tmp_path)

    def flip(d):
        at = _records(bytes(d), 0x08)[3] + 9 + 8 + 5  # message_end_time, a high byte
        d[at] ^= 0x10
    _edit_mcap(b, flip)
    ep = bag.read_episode(b)
    assert same_episode(ep, baseline)
    assert any("chunk index gives the chunk" in m for m in ep.metadata["index_mismatch"])
    verdict = _gate(ep)
    assert not verdict.passed and any(r.startswith("index mismatch:") for r in verdict.reasons)
    assert _gate(ep, allow_index_mismatch=True).passed == _gate(baseline).passed


@pytest.mark.parametrize("change", ["rename", "retype", "drop"])
def test_metadata_yaml_topics_never_make_a_stream_vanish(tmp_path, baseline, change):
    """A renamed, retyped or missing topic in metadata.yaml made a stream, the camera
    intrinsics or the device stamps vanish ("stream missing")."""
    b = _bag_copy(tmp_path)

    def edit(info):
        rows = info["topics_with_message_count"]
        row = next(r for r in rows if r["topic_metadata"]["name"] == "/gopro/image_raw/compressed")
        if change == "rename":
            row["topic_metadata"]["name"] = "/gopro/other"
        elif change == "retype":
            row["topic_metadata"]["type"] = "std_msgs/msg/String"
        else:
            rows.remove(row)
    _edit_meta(b, edit)
    ep = bag.read_episode(b)
    assert same_episode(ep, baseline) and ep.intrinsics is not None
    assert any("/gopro/image_raw/compressed" in m or "/gopro/other" in m for m in ep.metadata["index_mismatch"])
    assert not any("stream missing" in r for r in _gate(ep).reasons)


def test_metadata_listing_a_file_twice_does_not_double_the_messages(tmp_path, baseline):
    b = _bag_copy(tmp_path)
    _edit_meta(b, lambda info: info.update(relative_file_paths=info["relative_file_paths"] * 2))
    ep = bag.read_episode(b)
    assert same_episode(ep, baseline)
    assert any("lists fruit_0000.mcap 2 times" in m for m in ep.metadata["index_mismatch"])


def test_a_duplicated_chunk_is_read_once_and_named(tmp_path, baseline):
    """It was reported as "rosbags cannot read the bag (MemoryError: )"."""
    b = _bag_copy(tmp_path)

    def dup(d):
        chunks = _records(bytes(d), 0x06)
        a, nxt = chunks[4], chunks[5]
        d[nxt:nxt] = d[a:nxt]
    _edit_mcap(b, dup)
    ep = bag.read_episode(b)
    assert same_episode(ep, baseline)
    assert any("byte-identical copies" in m for m in ep.metadata["index_mismatch"])
    assert not any("MemoryError" in r for r in _gate(ep).reasons)


@pytest.mark.parametrize("fraction", [0.5, 0.95])
def test_a_truncated_episode_is_never_passed_as_complete(tmp_path, baseline, fraction):
    """Cut at 50 % or 95 %, 333 or 636 of 688 frames were exported as a complete episode."""
    b = _bag_copy(tmp_path)
    _edit_mcap(b, lambda d: d.__delitem__(slice(int(len(d) * fraction), None)))
    ep = bag.read_episode(b)
    assert len(ep["tactile"]) < len(baseline["tactile"])
    assert any("of the" in m and "/dexvitac/tactile" in m for m in ep.metadata["truncated"])
    reasons = _gate(ep).reasons
    assert any(r.startswith("truncated:") for r in reasons) and any(r.startswith("recovered:") for r in reasons)
    opt_in = _gate(ep, allow_truncated=True, allow_recovered=True)
    assert not any(r.split(":")[0] in ("truncated", "recovered") for r in opt_in.reasons)


def test_recovery_resyncs_after_inserted_bytes(tmp_path, baseline):
    """Inserting 1-64 bytes lost a median 47 % of the messages: the scan stopped there."""
    b = _bag_copy(tmp_path)
    (b / "metadata.yaml").unlink()

    def insert(d):
        at = _records(bytes(d), 0x06)[3] + 200  # inside the fourth chunk
        d[at:at] = b"\x5a" * 17
    _edit_mcap(b, insert)
    ep = bag.read_episode(b)
    total = sum(len(s) for s in baseline.streams.values())
    got = sum(len(s) for s in ep.streams.values())
    assert got >= 0.9 * total and ep.metadata["recovered"]
    assert any("resynchronised" in n or "dropped" in n for n in ep.metadata["recovery"])
    for name, s in ep.streams.items():  # what is kept is intact
        idx = np.searchsorted(baseline[name].host_ns, s.host_ns)
        assert np.array_equal(baseline[name].host_ns[idx], s.host_ns)


def test_damaged_framing_resyncs_on_the_next_chunk(tmp_path, baseline):
    b = _bag_copy(tmp_path)
    (b / "metadata.yaml").unlink()

    def smash(d):
        chunks = _records(bytes(d), 0x06)
        d[chunks[3] : chunks[3] + 9] = b"\x42" + struct.pack("<Q", 2**40)  # bad opcode, absurd length
        del d[chunks[-1] :]  # no summary, no chunk index: a killed recorder's file
    _edit_mcap(b, smash)
    ep = bag.read_episode(b)
    assert any("resynchronised on the chunk at byte" in n for n in ep.metadata["recovery"])
    assert ep["tactile"].host_ns[-1] > baseline["tactile"].host_ns[len(baseline["tactile"]) // 2]


def test_a_merged_foreign_mcap_is_an_index_mismatch(tmp_path):
    """It appeared as "denoised: IndexError"."""
    b = _bag_copy(tmp_path)
    shutil.copyfile(SAMPLE / "fruit_0001" / "fruit_0001.mcap", b / "fruit_0001.mcap")
    ep = bag.read_episode(b)
    assert any("fruit_0001.mcap is in the bag folder but not in metadata.yaml" in m for m in ep.metadata["index_mismatch"])
    assert any(r.startswith("index mismatch:") for r in _gate(ep).reasons)


def test_a_chunk_without_crc_among_checked_ones_is_named(tmp_path, baseline):
    """A flip inside a chunk with no CRC changed 20 tactile frames silently."""
    b = _bag_copy(tmp_path)

    def zero_crc(d):
        at = _records(bytes(d), 0x06)[2] + 9 + 24
        d[at : at + 4] = b"\0\0\0\0"
    _edit_mcap(b, zero_crc)
    ep = bag.read_episode(b)
    assert same_episode(ep, baseline)
    assert any("carry no CRC" in m for m in ep.metadata["index_mismatch"])


def test_no_stage_writes_into_what_it_reads(tmp_path):
    from dexvitac_lib.process.denoise import denoise_aligned
    from dexvitac_lib.retarget.stage import retarget_session
    from dexvitac_lib.process.sync import align_session

    session = _session(tmp_path / "session")
    before = _tree(session)
    with pytest.raises(ConfigError, match="lies inside the session"):
        align_session(session, session / "aligned", workers=1, progress=False)
    with pytest.raises(ConfigError, match="lies inside the aligned folder"):
        denoise_aligned(session, session / "denoised", workers=1, progress=False)
    with pytest.raises(ConfigError, match="lies inside the input"):
        retarget_session(tmp_path / "aligned", session, "inspire_xarm6", session / EPISODE)
    assert _tree(session) == before


def test_a_fifo_sidecar_is_refused_not_opened(tmp_path):
    from dexvitac_lib.io.truth import read_tactile_truth, read_truth

    (tmp_path / "truth.parquet").mkdir()
    os.mkfifo(tmp_path / "tactile_truth.npz")
    with time_limit(20):
        with pytest.raises(RecordingError, match="is a directory"):
            read_truth(tmp_path)
        with pytest.raises(RecordingError, match="FIFO"):
            read_tactile_truth(tmp_path)


def test_process_excludes_a_truncated_episode_with_its_reason(tmp_path):
    """An episode is never exported as complete when it is not."""
    from dataset_fixtures import make_session

    from dexvitac_lib.pipeline import ProcessConfig

    session = make_session(tmp_path / "session", episodes=2, duration_s=1.5)
    cut = load_session(session).episodes[1]
    f = next((session / cut.path).glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * 0.7)])
    res = process(session, tmp_path / "out", progress=False, config=ProcessConfig(workers=1))
    assert res["episodes"] == 1
    reason = res["excluded"][cut.episode_id]
    assert "truncated:" in reason and "recovered:" in reason
