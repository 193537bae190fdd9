"""Benchmark (a diagnosis): where the robot's hand loads the marker when the insertion
demonstrations are replayed open loop (issue #12). Per episode, at every 1 kHz physics
step: the impulse each hand link gives the marker (pads vs bare links), the first touch
(time, link) against the human's first pad contact (denoised tactile), the thumb pad's
distance from the marker's axis and how far its normal faces away from it at that touch,
whether the task's grasp model ever holds the marker, and where the marker ends.

Run:  BENCH_PROCESSED=PROCESSED python -m pytest tests/benchmarks/test_bench_insertion_contacts.py -m benchmarks -s -o addopts=""

``BENCH_PROCESSED``: a processed folder (``process data/sample --out PROCESSED``; without
it data/sample is processed here, slow). ``BENCH_EPISODES``: comma-separated ids (default:
the human's successful insertion demonstrations). Position layout, force-limited hand +
arm admittance (the ablation's ``force_limit+admittance``).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pybullet as p
import pytest

pytestmark = pytest.mark.benchmarks
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"
HUMAN_CONTACT_N = 0.2  # a pad of the human's thumb or index counts as touching above this (N)


def _contacts(processed: Path, episode_id: str) -> dict:
    from dexvitac_lib.io.session import load_session
    from dexvitac_lib.process.layout import processed_layout
    from dexvitac_lib.sim.env import EnvConfig, RobotEnv
    from dexvitac_lib.sim.replay import (
        _read_retargeted,
        _trajectory,
        ablation_variants,
        human_force_targets,
    )

    lay = processed_layout(processed)
    sess = load_session(lay.session_dir)
    rec = next(r for r in sess.episodes if r.episode_id == episode_id)
    df, f = _read_retargeted(lay.retargeted / episode_id)
    arm, hand = _trajectory(df, "arm_j", f), _trajectory(df, "hand_", f)
    human = human_force_targets(lay.denoised / episode_id, len(df))
    layout, controllers = ablation_variants()["force_limit+admittance"]
    env = RobotEnv(EnvConfig.from_episode(sess.episode_dir(rec), robot=lay.robot or "inspire_xarm6", layout=layout,
                                          camera_size=None, **controllers))
    env.reset(options={"q_arm": arm[0], "hand": hand[0]})
    task, plat, c = env.task, env.platform, env.client
    hb = plat.hand.body
    names = {-1: "palm"} | {j: p.getJointInfo(hb, j, physicsClientId=c)[12].decode()
                            for j in range(p.getNumJoints(hb, physicsClientId=c))}
    pads = set(plat.hand.pad_link.values())
    impulse: dict[str, float] = {}
    first: dict = {}
    held = [False]
    on_step = task.on_step

    def watched(client: int, t_s: float) -> None:
        on_step(client, t_s)
        held[0] |= task.grasp is not None and task.grasp.held
        for cp in p.getContactPoints(bodyA=task.marker, bodyB=hb, physicsClientId=c):
            if cp[9] <= 0:
                continue
            link = names[cp[4]] + (" [pad]" if cp[4] in pads else "")
            impulse[link] = impulse.get(link, 0.0) + cp[9] * env._dt
            if not first:
                mpos, mq = p.getBasePositionAndOrientation(task.marker, physicsClientId=c)
                axis = np.asarray(p.getMatrixFromQuaternion(mq)).reshape(3, 3)[:, 2]
                pos, quat = plat.hand.pad_frame("thumb")
                d = np.asarray(pos) - np.asarray(mpos)
                radial = d - (d @ axis) * axis
                normal = np.asarray(p.getMatrixFromQuaternion(list(quat))).reshape(3, 3)[:, 2]
                first.update(t_s=t_s, link=link, thumb_pad_axis_mm=1e3 * float(np.linalg.norm(radial)),
                             thumb_pad_facing_deg=float(np.degrees(np.arccos(np.clip(
                                 -normal @ radial / max(np.linalg.norm(radial), 1e-9), -1, 1)))))

    task.on_step = watched
    try:
        for k in range(1, len(df)):
            env.step_joints(arm[k], hand[k])
        low, _ = task.marker_ends(c)
        success, reason = task.outcome()
    finally:
        env.close()
    t = (df["t_anchor_ns"].to_numpy(np.int64) - int(df["t_anchor_ns"].iloc[0])) / 1e9
    touching = (human[:, :2] > HUMAN_CONTACT_N).any(axis=1)
    return {"episode": episode_id, "success": success, "reason": reason,
            "first_touch_s": first.get("t_s", np.nan), "first_link": first.get("link", "-"),
            "human_contact_s": float(t[np.argmax(touching)]) if touching.any() else np.nan,
            "thumb_pad_axis_mm": first.get("thumb_pad_axis_mm", np.nan),
            "thumb_pad_facing_deg": first.get("thumb_pad_facing_deg", np.nan),
            "pad_impulse_ns": sum(v for k, v in impulse.items() if k.endswith("[pad]")),
            "bare_impulse_ns": sum(v for k, v in impulse.items() if not k.endswith("[pad]")),
            "links": ", ".join(f"{k} {v:.2f}" for k, v in sorted(impulse.items(), key=lambda kv: -kv[1])),
            "ever_held": held[0], "marker_end_z_mm": 1e3 * float(low[2])}


def test_insertion_replay_contacts(tmp_path):
    from dexvitac_lib.io.session import load_session
    from dexvitac_lib.pipeline import ProcessConfig, process

    processed = os.environ.get("BENCH_PROCESSED")
    if processed:
        processed = Path(processed)
    else:
        processed = tmp_path / "processed"
        process(SAMPLE, processed, progress=False, config=ProcessConfig(robot="inspire_xarm6", workers=1))
    wanted = [e for e in os.environ.get("BENCH_EPISODES", "").split(",") if e]
    sess = load_session(SAMPLE)
    eps = wanted or [r.episode_id for r in sess.episodes if r.task == "insertion" and r.outcome == "success"]
    rows = pd.DataFrame([_contacts(processed, e) for e in eps])
    rows["touch_before_human_s"] = rows["human_contact_s"] - rows["first_touch_s"]
    pd.set_option("display.width", 250)
    print(f"\n{processed}: the robot hand's contacts with the marker (impulse in N s, 1 kHz):")
    print(rows.drop(columns=["links", "reason"]).round(3).to_string(index=False))
    print(rows[["episode", "links", "reason"]].to_string(index=False))
    assert len(rows) == len(eps) and np.isfinite(rows["marker_end_z_mm"]).all()
