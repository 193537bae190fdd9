"""The oracle replay through the environment, and a small version of the replay
benchmark (issue #12): a successful human demonstration, retargeted and replayed open
loop on inspire_xarm6, fails on the stiff platform and succeeds with the force-limited
hand and the compliant arm.

Limited to erasing: it is the only task whose replay succeeds so far (pipetting,
insertion and fruit replay at 0 % under every mechanism; see sim/replay.py and the
benchmark tests/benchmarks/test_bench_replay.py). The do-nothing failure is tested on
every task in test_sim_env.py. Slow (two ~13 s episodes at 1 kHz).
"""
from __future__ import annotations

import json
from pathlib import Path

from dexvitac_lib.process import denoise, sync
from dexvitac_lib.retarget.stage import retarget_episode
from dexvitac_lib.sim.replay import sim_mount_calibration
from dexvitac_lib.sim.replay import ablation_table, replay_ablation

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
EPISODE = "erasing_0003"  # a successful human demonstration whose replay transfers (of the re-recorded sample)


def test_oracle_replay_of_a_successful_demonstration(tmp_path):
    bag = SAMPLE / EPISODE
    proc = tmp_path / "proc"
    sync.align_episode_dir(bag, proc / "aligned" / EPISODE)
    denoise.denoise_aligned_dir(proc / "aligned" / EPISODE, proc / "denoised" / EPISODE)
    retarget_episode(proc / "aligned" / EPISODE, bag, "inspire_xarm6", proc / "retargeted" / EPISODE, calibration=sim_mount_calibration)
    (proc / "process.json").write_text(json.dumps({"session_dir": str(SAMPLE), "robot": "inspire_xarm6"}))
    rep = replay_ablation(proc, variants=["stiff", "force_limit+admittance"], episodes=[EPISODE], progress=False)
    table = ablation_table(rep).set_index("variant")
    assert table.loc["stiff", "human_success"] == 1 and table.loc["stiff", "episodes"] == 1
    stiff = rep["variants"]["stiff"]["episodes"][0]
    assert not stiff["success"] and "pressed too hard" in stiff["reason"], stiff["reason"]
    compliant = rep["variants"]["force_limit+admittance"]["episodes"][0]
    assert compliant["success"], compliant["reason"]
