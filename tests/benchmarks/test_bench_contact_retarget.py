"""Benchmark: how well the robot's pads sit where the human's touch, plain F_R vs
contact-aware F_R, against the ground truth of the simulated rig (issue #12); and the
glove-calibration bias (nominal vs prompted-pose calibration) against the operator's true
calibration (``GloveCalibration.for_operator`` of the sidecar's operator, which the rig's
glove model applied; what remains is the glove's noise and drift, < 1 deg).

Run:  python -m pytest tests/benchmarks/test_bench_contact_retarget.py -m benchmarks -s -o addopts=""

``BENCH_BEFORE`` / ``BENCH_AFTER``: processed folders (``aligned/``, ``denoised/``,
``retargeted/``) retargeted with plain F_R and nominal glove calibration (before) and with
the pipeline's default (after: contact-aware, prompted-pose calibration). Without them
both are made from ``data/sample`` (slow: two retargetings). ``BENCH_ALSO``: more
retargetings to compare, ``name=folder`` comma-separated (e.g. an older contact-aware F_R).
``BENCH_EPISODES`` limits the episodes (default: the human's successes).

Besides the alignment on contact frames it prints each retargeting's largest change in one
frame (60 Hz anchors) per episode, averaged per task: of the flange position (mm) and of a
hand actuator (deg) - what the platform's servos are asked to follow.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.benchmarks
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"


def _processed(tmp: Path) -> tuple[Path, Path]:
    from dexvitac_lib.pipeline import ProcessConfig, process
    from dexvitac_lib.retarget.stage import RetargetConfig, retarget_aligned
    from dexvitac_lib.sim.replay import sim_mount_calibration

    after = tmp / "after"
    process(SAMPLE, after, progress=False, config=ProcessConfig(robot="inspire_xarm6", workers=1))
    before = tmp / "before"
    retarget_aligned(after / "aligned", before / "retargeted", "inspire_xarm6", progress=False,
                     calibration=sim_mount_calibration, config=RetargetConfig(contact=None))
    (before / "aligned").symlink_to(after / "aligned")
    (before / "denoised").symlink_to(after / "denoised")
    return before, after


def test_contact_alignment_and_glove_bias_against_ground_truth(tmp_path):
    from dexvitac_lib.bodies.glove import GloveCalibration, fit_calibration
    from dexvitac_lib.bodies.handmodel import HandKinematics
    from dexvitac_lib.bodies.robots import get_robot
    from dexvitac_lib.io.session import load_session
    from dexvitac_lib.process.denoise import read_denoised
    from dexvitac_lib.retarget.contact import ContactConfig, alignment_errors
    from dexvitac_lib.retarget.human import f_h
    from dexvitac_lib.retarget.ik import HUMAN_TO_ROBOT_R
    from dexvitac_lib.retarget.stage import glove_at_anchors, hand_columns
    from dexvitac_lib.sim.sensors import prompted_calibration_recording

    if os.environ.get("BENCH_BEFORE") and os.environ.get("BENCH_AFTER"):
        before, after = Path(os.environ["BENCH_BEFORE"]), Path(os.environ["BENCH_AFTER"])
    else:
        before, after = _processed(tmp_path)
    runs = {"before": before, "after": after}
    for item in filter(None, os.environ.get("BENCH_ALSO", "").split(",")):
        name, _, folder = item.partition("=")
        runs[name] = Path(folder)
    robot = get_robot("inspire_xarm6")
    kin = HandKinematics(robot.hand())
    R_mount = Rotation.from_quat(robot.mount_quat).as_matrix()
    sess = load_session(SAMPLE)
    wanted = [e for e in os.environ.get("BENCH_EPISODES", "").split(",") if e]
    recs = [r for r in sess.episodes if (r.episode_id in wanted if wanted else r.outcome == "success")]
    rows, glove = [], []
    for r in recs:
        e = r.episode_id
        ergo, _ = glove_at_anchors(after / "aligned" / e, sess.episode_dir(r))
        truth_cal = GloveCalibration.for_operator(json.loads((sess.episode_dir(r) / "sim_episode.json").read_text())["operator"])
        truth = f_h(ergo, calibration=truth_cal)
        force = np.asarray(read_denoised(after / "denoised" / e)["force"], float).sum(axis=(2, 3))
        touching = force > ContactConfig().contact_n
        for name, cal in (("nominal", None), ("prompted", fit_calibration(*prompted_calibration_recording(r.operator)))):
            est = f_h(ergo, calibration=cal)
            err = 1e3 * np.linalg.norm(est.tips - truth.tips, axis=2)
            pinch = touching[:, 0] & touching[:, 1]
            gap = lambda h: np.linalg.norm(h.tips[pinch, 0] - h.tips[pinch, 1], axis=1)  # noqa: E731
            glove.append({"episode": e, "calibration": name, "thumb_mm": err[:, 0].mean(),
                          "fingers_mm": err[:, 1:].mean(), "thumb_index_gap_bias_mm":
                          1e3 * float(np.mean(gap(est) - gap(truth))) if pinch.any() else np.nan})
        tips = truth.tips @ HUMAN_TO_ROBOT_R.T
        normals = truth.normals @ HUMAN_TO_ROBOT_R.T
        dfs = {k: pd.read_parquet(p / "retargeted" / e / "retargeted.parquet") for k, p in runs.items()}
        for k, df in dfs.items():
            acts = df[list(hand_columns(robot))].to_numpy(float)
            # the wrist offset the contact alignment gave the arm: the flange's displacement
            # against plain F_R's, in the hand base frame (the same arm IK made both)
            ee = {kk: d[["ee_x", "ee_y", "ee_z"]].to_numpy(float) for kk, d in dfs.items()}
            Rh = Rotation.from_quat(df[["ee_qx", "ee_qy", "ee_qz", "ee_qw"]].to_numpy(float)).as_matrix() @ R_mount
            off = np.einsum("nji,nj->ni", Rh, ee[k] - ee["before"])
            a = alignment_errors(kin, acts, off, tips, normals, touching)
            steps = {"max_step_ee_mm": 1e3 * float(np.linalg.norm(np.diff(ee[k], axis=0), axis=1).max()),
                     "max_step_act_deg": float(np.degrees(np.abs(np.diff(acts, axis=0))).max())}
            rows.append({"episode": e, "task": r.task, "retarget": k, **steps,
                         **{m: float(np.mean(v)) if v.size else np.nan for m, v in a.items()}})
    g = pd.DataFrame(glove)
    t = pd.DataFrame(rows)
    print("\nglove calibration against the operator's true calibration (mean over anchors):")
    print(g.groupby("calibration")[["thumb_mm", "fingers_mm", "thumb_index_gap_bias_mm"]].mean().round(2).to_string())
    print("\nrobot pads vs the human's true pads on contact frames (mean per episode, then per task):")
    print(t.groupby(["task", "retarget"])[["pad_mm", "normal_deg", "aperture_mm", "centroid_mm", "facing_deg"]]
          .mean().round(1).to_string())
    print("\nlargest change in one frame (per episode, then mean / max per task):")
    print(t.groupby(["task", "retarget"])[["max_step_ee_mm", "max_step_act_deg"]].agg(["mean", "max"]).round(1).to_string())
    assert len(t) == len(runs) * len(recs) and np.isfinite(t["pad_mm"]).all()
