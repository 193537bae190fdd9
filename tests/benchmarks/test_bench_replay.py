"""Benchmark: open-loop replay success of the human's demonstrations on the robot, per
task, action layout and low-level mechanism (the ablation of issue #12; prints a table).

Run:  python -m pytest tests/benchmarks/test_bench_replay.py -m benchmarks -s -o addopts=""

It processes ``data/sample`` (or ``BENCH_SESSION``) with the pipeline (align, denoise,
retarget) into a temporary folder, then replays the human's successful demonstrations
under every variant of ``sim.replay.ablation_variants``. ``BENCH_EPISODES``
(comma-separated ids) limits the episodes, ``BENCH_VARIANTS`` the variants. The same
table comes from the CLI: ``python -m dexvitac_lib replay PROCESSED --out results.json``.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmarks
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"


def test_replay_success_per_task_layout_and_mechanism(tmp_path):
    from dexvitac_lib.pipeline import ProcessConfig, process
    from dexvitac_lib.sim.replay import ablation_table, replay_ablation

    session = Path(os.environ.get("BENCH_SESSION", SAMPLE))
    episodes = [e for e in os.environ.get("BENCH_EPISODES", "").split(",") if e] or None
    variants = [v for v in os.environ.get("BENCH_VARIANTS", "").split(",") if v] or None
    process(session, tmp_path / "proc", progress=False, config=ProcessConfig(robot="inspire_xarm6", workers=1))
    t0 = time.perf_counter()
    rep = replay_ablation(tmp_path / "proc", variants=variants, episodes=episodes, progress=True)
    table = ablation_table(rep)
    print(f"\nreplay ablation on {session.name} ({time.perf_counter() - t0:.0f} s wall):")
    print(table.to_string(index=False))
    assert len(table) > 0 and (table["robot_success"] <= table["episodes"]).all()
