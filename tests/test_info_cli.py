"""`info` summaries and the CLI (`python -m dexvitac_lib`)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dexvitac_lib.__main__ import main
from dexvitac_lib.parallel import Executor
from dexvitac_lib.io.bag import EpisodeWriter
from dexvitac_lib.testing.synthetic_source import SyntheticSource
from dexvitac_lib.io.info import format_summary, summarize
from dexvitac_lib.io.streams import STREAM_NAMES, STREAMS


def test_summary_of_a_clean_episode(synthetic_bag):
    s = summarize(synthetic_bag)
    assert s["kind"] == "episode" and not s["recovered"]
    assert s["duration_s"] == pytest.approx(3.0, abs=0.02)
    for name in STREAM_NAMES:
        st = s["streams"][name]
        assert st["count"] == 3 * STREAMS[name].rate_hz
        assert st["rate_hz"] == pytest.approx(STREAMS[name].rate_hz, rel=0.01)
        assert st["gaps"]["count"] == 0 and st["device_stamps"]
        assert st["drops"]["missing"] == 0
    tactile = s["streams"]["tactile"]["drops"]
    assert tactile["seq_gaps"] == 0 and tactile["samples_short"] == 0 and tactile["samples_total"] == 3000
    json.dumps(s)  # JSON-able
    table = format_summary(s)
    assert "tactile" in table and "180" in table


def test_summary_finds_gaps_and_drops(tmp_path):
    tactile = [s for s in SyntheticSource("tactile", 2.0) if not 30 <= int(s.data["seq"]) < 40]
    glove = [s for s in SyntheticSource("glove", 2.0) if not 100 <= s.host_ns % 10**10 // 10**7 < 150]
    with EpisodeWriter(tmp_path / "ep") as w:
        for s in sorted(tactile + glove, key=lambda s: s.host_ns):
            w.write(s)
    s = summarize(tmp_path / "ep")
    t = s["streams"]["tactile"]
    assert t["drops"]["seq_gaps"] == 10
    lost = sum(int(x.data["n_samples"]) for x in SyntheticSource("tactile", 2.0) if 30 <= int(x.data["seq"]) < 40)
    assert t["drops"]["samples_short"] == lost
    assert t["drops"]["missing"] == 10
    assert t["gaps"]["count"] == 1 and t["gaps"]["longest_s"] == pytest.approx(11 / 60, abs=0.002)
    g = s["streams"]["glove"]
    assert g["gaps"]["count"] == 1 and g["drops"]["missing"] == 60
    assert g["gaps"]["first"][0]["length_s"] == pytest.approx(0.5, abs=0.01)


def test_cli_collect_then_info_on_the_session(tmp_path, capsys):
    assert main(["collect", "--task", "fruit", "--episodes", "2", "--seed", "3", "--out", str(tmp_path / "s"), "--synthetic", "--duration", "0.5"]) == 0
    assert "wrote 2 episodes" in capsys.readouterr().out
    assert main(["info", str(tmp_path / "s"), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["kind"] == "session" and len(s["episodes"]) == 2
    assert s["totals"]["pose"] == 200 and s["demos_per_hour"]["episodes"] == 2
    assert main(["info", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "fruit_0001" in out and "demos/hour" in out


def test_cli_errors_are_one_line_and_exit_2(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope" in err and "Traceback" not in err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "bad.mcap").write_bytes(b"\x00" * 100)
    assert main(["info", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert main(["collect", "--task", "fruit", "--episodes", "1", "--out", str(tmp_path / "c"), "--synthetic", "--duration", "0.2"]) == 0
    assert main(["collect", "--task", "fruit", "--episodes", "1", "--out", str(tmp_path / "c"), "--synthetic"]) == 2


def test_info_runs_as_a_module_without_heavy_imports(synthetic_bag):
    code = (
        "import sys, runpy; sys.argv = ['dexvitac_lib', 'info', sys.argv[1]];"
        "from dexvitac_lib.__main__ import main; rc = main(sys.argv[1:]);"
        "heavy = [m for m in ('pybullet', 'torch') if m in sys.modules];"
        "print('HEAVY', heavy); sys.exit(rc)"
    )
    r = subprocess.run([sys.executable, "-c", code, str(synthetic_bag)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout and "pose" in r.stdout
    r = subprocess.run([sys.executable, "-m", "dexvitac_lib", "info", str(synthetic_bag / "nothing")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "nothing" in r.stderr


def test_cli_collect_uses_the_simulated_rig_unless_synthetic(tmp_path, monkeypatch, capsys):
    import dexvitac_lib.__main__ as cli
    from dexvitac_lib.testing.synthetic import collect_synthetic

    calls = []

    def fake_collect_session(task, episodes, seed, out_dir, **kw):
        calls.append((task, episodes, seed, out_dir, kw))
        return collect_synthetic(task, episodes, seed, out_dir, duration_s=0.2)

    monkeypatch.setattr(cli, "_sim_collect", lambda: fake_collect_session)
    assert main(["collect", "--task", "erasing", "--episodes", "1", "--seed", "5", "--out", str(tmp_path / "sim"), "--duration", "3"]) == 0
    assert calls == [("erasing", 1, 5, tmp_path / "sim", {"duration_s": 3.0, "camera": True, "workers": Executor(workers=1)})]
    assert main(["collect", "--task", "all", "--episodes", "1", "--out", str(tmp_path / "sim2"), "--no-camera",
                 "--camera-size", "96", "80", "--operators", "ann", "bob"]) == 0
    assert calls[-1] == ("all", 1, 0, tmp_path / "sim2", {"camera": False, "camera_size": (96, 80), "operators": ("ann", "bob"), "workers": Executor(workers=1)})
    calls.pop()
    assert main(["collect", "--task", "erasing", "--episodes", "1", "--out", str(tmp_path / "syn"), "--synthetic", "--duration", "0.2"]) == 0
    assert len(calls) == 1  # --synthetic never calls the simulated rig
    assert "wrote 1 episodes" in capsys.readouterr().out
