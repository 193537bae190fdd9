"""Every subcommand refuses a missing path, an empty folder and the wrong kind of folder
with one line naming the path and what it expected, and a non-zero exit status."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from dexvitac_lib.__main__ import build_parser, main
from dexvitac_lib.folders import folder_kind


def _make(root: Path, kind: str) -> Path:
    """A folder that looks like ``kind`` (only the files that identify it: the commands must
    refuse it before reading anything else)."""
    d = root / kind
    d.mkdir(parents=True)
    if kind == "session":
        (d / "session.json").write_text(json.dumps({"episodes": []}))
    elif kind == "aligned":
        (d / "session_report.json").write_text("{}")
    elif kind == "processed":
        (d / "process.json").write_text(json.dumps({"session_dir": "../session", "robot": "inspire_xarm6"}))
    elif kind == "retargeted":
        (d / "ep_0000").mkdir()
        (d / "ep_0000" / "retargeted.parquet").write_bytes(b"")
    return d


# command -> (argv with {} for the input path, the kind it wants, a wrong kind to give it)
CASES = {
    "info": (["info", "{}"], "session", "aligned"),
    "align": (["align", "{}", "--out", "{out}"], "session", "aligned"),
    "denoise": (["denoise", "{}", "--out", "{out}"], "aligned", "session"),
    "retarget": (["retarget", "{}", "--out", "{out}"], "aligned", "session"),
    "export": (["export", "{}", "--out", "{out}"], "processed", "session"),
    "process": (["process", "{}", "--out", "{out}"], "session", "aligned"),
    "view": (["view", "{}", "--out", "{out}"], "episode", "session"),
}


def _run(argv: list[str], path: Path, out: Path, capsys) -> tuple[int, str]:
    rc = main([a.replace("{}", str(path)).replace("{out}", str(out)) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.err


@pytest.mark.parametrize("command", sorted(CASES))
def test_refuses_missing_empty_and_wrong_kind(command, tmp_path, capsys):
    argv, wanted, wrong = CASES[command]
    out = tmp_path / "out"
    missing = tmp_path / "no_such_folder"
    empty = tmp_path / "empty"
    empty.mkdir()
    other = _make(tmp_path, wrong)
    assert folder_kind(other) == wrong
    for path, says in ((missing, "does not exist"), (empty, "is an empty folder"), (other, f"is a{'n' if wrong[0] in 'aeiou' else ''}")):
        rc, err = _run(argv, path, out, capsys)
        lines = [line for line in err.splitlines() if line.strip() and "pybullet build time" not in line]
        assert rc != 0, (command, path)
        assert len(lines) == 1, (command, path, err)
        assert str(path) in lines[0] and says in lines[0] and "expected" in lines[0], lines[0]
    assert not out.exists()  # nothing written for a refused input


def test_collect_refuses_an_existing_session_or_a_file(tmp_path, capsys):
    session = _make(tmp_path, "session")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for path, says in ((session, "is a raw session folder"), (a_file, "is a file")):
        rc = main(["collect", "--task", "pipetting", "--episodes", "1", "--synthetic", "--out", str(path)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and str(path) in err[0] and says in err[0] and "expected a new" in err[0]


def test_robot_choices_come_from_the_registry_and_help_shows_defaults(capsys):
    from dexvitac_lib.bodies.robots import robot_names

    with pytest.raises(SystemExit):
        build_parser().parse_args(["process", "x", "--out", "y", "--robot", "no_such_robot"])
    err = capsys.readouterr().err
    assert all(name in err for name in robot_names())
    for command in ("process", "retarget"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
        assert "(default: inspire_xarm6)" in text and all(name in text for name in robot_names())
        assert "``" not in text and "`" not in text
