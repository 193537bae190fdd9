"""F_H (glove -> human hand) and the retarget stage (aligned episode -> robot trajectory)."""
import json

import numpy as np
import pandas as pd
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.io import bag
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.retarget import robot_names
from dexvitac_lib.retarget.human import ergonomics_to_joints, f_h, frozen_frames, human_kinematics
from dexvitac_lib.reports import StageReport
from dexvitac_lib.retarget.stage import (ArmCalibration, Retargeter, hand_columns, retarget_columns, retarget_episode, retarget_session)
from dexvitac_lib.sim import world
from dexvitac_lib.bodies.human_hand import JOINT_LIMITS_RAD, PINCH_POSES_DEG, HandParams, HumanHand
from dexvitac_lib.bodies.glove import GloveCalibration
from dexvitac_lib.sim.sensors import GloveConfig, GloveModel
from dexvitac_lib.io.streams import FINGERS, Sample

ISSUE_COLUMNS = ["t_anchor_ns", "hand_thumb_yaw", "hand_thumb_pitch", "hand_index", "hand_middle", "hand_ring",
                 "hand_little", "ee_x", "ee_y", "ee_z", "ee_qx", "ee_qy", "ee_qz", "ee_qw",
                 "arm_j1", "arm_j2", "arm_j3", "arm_j4", "arm_j5", "arm_j6", "fingertip_err_mm",
                 "glove_held", "pose_held", "ee_clamped", "unreachable"]


# ------------------------------------------------------------------------ F_H ----
@pytest.mark.parametrize("scale", [0.17, 0.21])
def test_fh_forward_kinematics_equals_pybullet(scale):
    params = HandParams(scale=scale)
    kin = human_kinematics(params)
    rng = np.random.default_rng(int(scale * 100))
    Q = rng.uniform(JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1], (6, 20))
    frames = kin.pad_frames(Q)  # batched over frames
    c = world.connect()
    try:
        hand = HumanHand(c, params, base_pos=(0.1, -0.2, 0.4), base_quat=Rotation.random(random_state=3).as_quat())
        for q, F in zip(Q, frames):
            hand.reset(q=q)
            inv = p.invertTransform(*[v.tolist() for v in hand.wrist_pose()])
            for k, finger in enumerate(FINGERS):
                pos, quat = p.multiplyTransforms(*inv, *[v.tolist() for v in hand.pad_frame(finger)])
                np.testing.assert_allclose(pos, F[k, :3, 3], atol=1e-6)
                np.testing.assert_allclose(np.reshape(p.getMatrixFromQuaternion(quat), (3, 3)), F[k, :3, :3],
                                           atol=1e-5)
    finally:
        world.disconnect(c)
    np.testing.assert_allclose(kin.fingertips(Q[2]), frames[2, :, :3, 3])  # single frame


def test_fh_inverts_the_operator_glove_calibration():
    rng = np.random.default_rng(0)
    lo, hi = JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1]
    q = rng.uniform(lo + 0.15 * (hi - lo), hi - 0.15 * (hi - lo), (50, 20))
    cal = GloveCalibration.for_operator("op7")
    quiet = GloveConfig(noise_deg=0, drift_deg_per_sqrt_s=0, dropout_rate_hz=0)
    ergo, _ = GloveModel(quiet, cal, rng).measure(q, np.arange(50, dtype=np.int64) * 8_333_333)
    q_back, held = ergonomics_to_joints(ergo, cal)
    np.testing.assert_allclose(q_back, q, atol=1e-5)  # float32 ergonomics
    assert not held.any()
    nominal, _ = ergonomics_to_joints(ergo)  # without the calibration: off by its offsets
    assert np.abs(nominal - q).max() > np.radians(3)
    wild = np.full((1, 20), 500.0)
    np.testing.assert_allclose(ergonomics_to_joints(wild)[0][0], hi)  # clipped to the hand's limits


def test_fh_glove_dropout_held_and_flagged():
    ergo = np.tile(PINCH_POSES_DEG["index"], (6, 1)) + np.arange(6)[:, None]
    ergo[[0, 3, 4]] = np.nan
    ergo[4, 2] = 10.0  # partly lost is lost
    state = f_h(ergo)
    assert state.held.tolist() == [True, False, False, True, True, False]
    np.testing.assert_array_equal(state.q[0], state.q[1])  # leading dropout takes the first good frame
    np.testing.assert_array_equal(state.q[3], state.q[2])
    np.testing.assert_array_equal(state.tips[4], state.tips[2])
    assert state.tips.shape == (6, 5, 3) and np.isfinite(state.tips).all()
    np.testing.assert_allclose(np.linalg.norm(state.normals, axis=-1), 1.0)
    frozen = np.vstack([ergo[1], ergo[1], ergo[2], ergo[2] + 1e-3])
    assert frozen_frames(frozen).tolist() == [False, True, False, False]
    with pytest.raises(ConfigError, match="none of the 2 frames"):
        f_h(np.full((2, 20), np.nan))


# ------------------------------------------------------------------ the stage ----
ANCHOR_NS = 16_666_667
T0 = 1_767_258_000_000_000_000


def _episode(tmp_path, motion_m: np.ndarray, name="ep0", n_anchors=48):
    """A synthetic recording: glove at 120 Hz closing a pinch (with a frozen stretch), T265
    at 200 Hz translating by ``motion_m`` (T265 axes) over the episode, and its aligned
    table (anchors at 60 Hz, some without a glove / pose match)."""
    dur = n_anchors * ANCHOR_NS
    t_g = np.arange(0, dur + 1, 8_333_333)
    t_p = np.arange(0, dur + 1, 5_000_000)
    s = np.clip(t_g / dur, 0, 1)[:, None]
    ergo = (s * PINCH_POSES_DEG["index"] + 0.01 * np.sin(np.arange(len(t_g)))[:, None]).astype(np.float32)
    if len(ergo) > 46:
        ergo[41:46] = ergo[40]  # the glove's radio dropped: Manus repeats the last values
    pos = (t_p / dur)[:, None] * np.asarray(motion_m)[None]
    bag_dir = tmp_path / "session" / name
    with bag.EpisodeWriter(bag_dir) as w:
        for t, e in zip(t_g, ergo):
            w.write(Sample("glove", int(T0 + t), None, {"ergonomics": e}))
        for t, x in zip(t_p, pos):
            w.write(Sample("pose", int(T0 + t), None, {
                "position": x, "orientation": np.array([0.0, 0.0, 0.0, 1.0]), "linear_velocity": np.zeros(3),
                "angular_velocity": np.zeros(3), "confidence": np.uint8(3)}))
    k = np.arange(n_anchors)
    gi = pd.array(2 * k, dtype="Int64")
    gi[[10, 11][: max(0, n_anchors - 10)]] = pd.NA
    pi = pd.array(np.round(k * ANCHOR_NS / 5_000_000).astype(int), dtype="Int64")
    if n_anchors > 30:
        pi[30] = pd.NA
    aligned = tmp_path / "aligned" / name
    aligned.mkdir(parents=True)
    pd.DataFrame({"t_anchor_ns": T0 + k * ANCHOR_NS, "tactile_index": pd.array(k, dtype="Int64"),
                  "camera_index": pd.array([pd.NA] * n_anchors, dtype="Int64"), "glove_index": gi,
                  "pose_index": pi}).to_parquet(aligned / "aligned.parquet")
    (aligned / "sync_report.json").write_text(json.dumps({"episode_id": name, "bag_dir": str(bag_dir)}))
    return aligned, bag_dir, pos


@pytest.fixture(scope="module")
def engine():
    with Retargeter("inspire_xarm6") as e:
        yield e


def _calibration(engine, R_c2b):
    """The T265 starts where the flange of a comfortable arm pose puts it."""
    fpos, fquat = engine.arm.fk(np.array([0.0, -0.3, -0.6, 0.0, 0.9, 0.0]))
    F = np.eye(4)
    F[:3, :3], F[:3, 3] = Rotation.from_quat(fquat).as_matrix(), fpos
    T = F @ np.linalg.inv(engine.G)
    return ArmCalibration(R_c2b, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()), fpos


def test_stage_writes_the_issue_columns_and_follows_eq2(tmp_path, engine):
    R_c2b = Rotation.from_euler("xyz", [90, 0, -90], degrees=True).as_matrix()  # T265 axes -> base
    aligned, bag_dir, pos = _episode(tmp_path, [0.06, 0.04, -0.05])
    cal, f0 = _calibration(engine, R_c2b)
    out = tmp_path / "rt"
    rep = retarget_episode(aligned, bag_dir, engine, out, calibration=cal)
    df = pd.read_parquet(out / "retargeted.parquet")
    assert list(df.columns) == ISSUE_COLUMNS == list(retarget_columns("inspire_xarm6", 6))
    assert len(df) == 48 and df["t_anchor_ns"].dtype == np.int64
    # Eq. 2: the flange moves by R_c2b times the T265's displacement (no rotation here)
    pi = np.round(np.arange(48) * ANCHOR_NS / 5_000_000).astype(int)
    pi[30] = pi[29]  # held pose
    expected = f0 + (pos[pi] - pos[pi[0]]) @ R_c2b.T
    np.testing.assert_allclose(df[["ee_x", "ee_y", "ee_z"]].to_numpy(), expected, atol=1e-3)
    assert df["ee_qw"].min() >= 0 and not df["unreachable"].any() and rep["unreachable"] == 0
    # the hand closes the pinch: thumb turns in, index flexes, the middle finger stays; in limits
    lo, hi = engine.spec.actuator_limits()
    hand = df[list(hand_columns("inspire_xarm6"))].to_numpy()
    assert (hand >= lo - 1e-9).all() and (hand <= hi + 1e-9).all()
    rise = hand[-1] - hand[0]
    assert rise[0] > 0.2 and rise[2] > 0.5 and abs(rise[3]) < 0.05  # thumb yaw, index, middle
    assert np.isfinite(df["fingertip_err_mm"]).all() and df["fingertip_err_mm"].max() < 40
    # glove dropouts (no match at anchors 10, 11; frozen messages 41-45 = anchors 21, 22) and a pose gap
    assert np.flatnonzero(df["glove_held"]).tolist() == [10, 11, 21, 22]
    np.testing.assert_array_equal(hand[10], hand[9])
    np.testing.assert_array_equal(hand[11], hand[9])
    assert np.flatnonzero(df["pose_held"]).tolist() == [30]
    report = json.loads((out / "retarget_report.json").read_text())
    assert report["glove_held"] == 4 and report["pose_held"] == 1 and report["frames"] == 48
    assert report["calibration"]["R_c2b"] == np.round(R_c2b, 9).tolist()


def test_unreachable_targets_are_clamped_flagged_and_counted(tmp_path, engine):
    aligned, bag_dir, _ = _episode(tmp_path, [0.0, 0.0, -2.0])  # 2 m: far beyond the arm
    cal, _ = _calibration(engine, Rotation.from_euler("xyz", [90, 0, -90], degrees=True).as_matrix())
    rep = retarget_episode(aligned, bag_dir, engine, tmp_path / "rt", calibration=cal)
    df = pd.read_parquet(tmp_path / "rt" / "retargeted.parquet")
    clamped = df["ee_clamped"].to_numpy()
    assert 0 < clamped.sum() < len(df) and not clamped[0]
    assert rep["ee_clamped"] == clamped.sum() and rep["unreachable"] == df["unreachable"].sum() >= clamped.sum()
    assert (df["unreachable"] | ~df["ee_clamped"]).all()  # every clamped frame is unreachable
    d = np.linalg.norm(df[["ee_x", "ee_y", "ee_z"]].to_numpy() - engine.arm.shoulder, axis=1)
    assert d.max() <= engine.arm.reach_m + 0.01  # the arm went to the clamp, not beyond its reach
    q = df[[f"arm_j{i}" for i in range(1, 7)]].to_numpy()
    assert (q >= engine.arm.lower - 1e-9).all() and (q <= engine.arm.upper + 1e-9).all()


def test_unknown_robot_lists_the_valid_names(tmp_path):
    aligned, bag_dir, _ = _episode(tmp_path, [0.0, 0.0, 0.0], n_anchors=4)
    for call in (lambda: retarget_episode(aligned, bag_dir, "rh56_on_ur5", tmp_path / "x"),
                 lambda: retarget_session(tmp_path / "aligned", tmp_path / "session", "rh56_on_ur5", tmp_path / "x")):
        with pytest.raises(ConfigError) as err:
            call()
        assert "rh56_on_ur5" in str(err.value) and all(n in str(err.value) for n in robot_names())
    from dexvitac_lib.__main__ import main

    with pytest.raises(SystemExit) as exit_:  # argparse refuses it against the registry's choices
        main(["retarget", str(tmp_path / "aligned"), "--session", str(tmp_path / "session"),
              "--robot", "rh56_on_ur5", "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2


def test_allegro_hand_columns_are_its_actuators():
    cols = hand_columns("allegro_xarm6")
    assert len(cols) == 16 and cols[0] == "hand_index_j0" and cols[-1] == "hand_thumb_j3"
    assert retarget_columns("inspire_panda", 7)[14:21] == tuple(f"arm_j{i}" for i in range(1, 8))


def test_cli_retargets_a_session(tmp_path):
    from dexvitac_lib.__main__ import main
    from dexvitac_lib.io.session import EpisodeRecord, Session

    _episode(tmp_path, [0.02, 0.0, 0.0], name="demo_0000", n_anchors=12)
    sess = Session.create(tmp_path / "session")
    for eid in ("demo_0000", "demo_0001"):  # the second was never aligned
        sess.add(EpisodeRecord(eid, "pipetting", "lab", "op1", T0, T0 + 1, 1e-9, "success", eid))
    sess.save()
    # an alignment report as written before StageReport (read back all the same)
    (tmp_path / "aligned" / "session_report.json").write_text(json.dumps({"session_dir": str(tmp_path / "session")}))
    assert main(["retarget", str(tmp_path / "aligned"), "--robot", "inspire_xarm6", "--out", str(tmp_path / "rt")]) == 0
    rep = StageReport.from_json((tmp_path / "rt" / "retarget_report.json").read_text())
    status = {e["episode_id"]: e["status"] for e in rep.details}
    assert status == {"demo_0000": "retargeted", "demo_0001": "missing"}
    assert rep.summary["totals"]["frames"] == 12 and rep.failed == {} and rep.done == ["demo_0000"]
    df = pd.read_parquet(tmp_path / "rt" / "demo_0000" / "retargeted.parquet")
    assert list(df.columns) == ISSUE_COLUMNS
    assert json.loads((tmp_path / "rt" / "demo_0000" / "retarget_report.json").read_text())["calibration"][
        "source"].startswith("robot home")


def test_cli_uses_the_operators_glove_calibration_file(tmp_path):
    """``retarget --glove-calibration FILE``: the operator's calibration from the file is inverted
    (the hand moves against nominal), other operators stay nominal, and a bad file is named."""
    from dexvitac_lib.__main__ import main
    from dexvitac_lib.bodies.glove import load_glove_calibrations, save_glove_calibrations
    from dexvitac_lib.io.session import EpisodeRecord, Session

    _episode(tmp_path, [0.02, 0.0, 0.0], name="demo_0000", n_anchors=12)
    sess = Session.create(tmp_path / "session")
    sess.add(EpisodeRecord("demo_0000", "pipetting", "lab", "op1", T0, T0 + 1, 1e-9, "success", "demo_0000"))
    sess.save()
    (tmp_path / "aligned" / "session_report.json").write_text(json.dumps({"session_dir": str(tmp_path / "session")}))
    cal = GloveCalibration.for_operator("someone else", offset_sd_deg=8.0)
    f = save_glove_calibrations(tmp_path / "gloves.json", {"op1": cal})
    assert load_glove_calibrations(f) == {"op1": cal}
    hand = list(hand_columns("inspire_xarm6"))
    runs = {}
    for name, extra in (("nominal", []), ("file", ["--glove-calibration", str(f)])):
        assert main(["retarget", str(tmp_path / "aligned"), "--robot", "inspire_xarm6",
                     "--out", str(tmp_path / name), *extra]) == 0
        runs[name] = pd.read_parquet(tmp_path / name / "demo_0000" / "retargeted.parquet")[hand].to_numpy()
    assert np.abs(runs["file"] - runs["nominal"]).max() > 1e-3  # rad: the calibration was used
    save_glove_calibrations(f, {"op2": cal})  # only another operator: op1 nominal again
    assert main(["retarget", str(tmp_path / "aligned"), "--out", str(tmp_path / "other"), "--glove-calibration", str(f)]) == 0
    np.testing.assert_array_equal(
        pd.read_parquet(tmp_path / "other" / "demo_0000" / "retargeted.parquet")[hand].to_numpy(), runs["nominal"])
    f.write_text('{"operators": {"op1": {"offset_deg": [NaN' + ', 0' * 19 + '], "scale": [1' + ', 1' * 19 + ']}}}')
    with pytest.raises(RecordingError, match="finite"):
        load_glove_calibrations(f)
    f.write_text('{"operators": {"op1": {"offset_deg": [1, 2]}}}')
    with pytest.raises(RecordingError, match=r"gloves\.json.*unreadable.*KeyError"):
        load_glove_calibrations(f)
    assert main(["retarget", str(tmp_path / "aligned"), "--out", str(tmp_path / "bad"), "--glove-calibration", str(f)]) != 0


def test_simulated_episodes_get_their_operators_prompted_calibration(tmp_path):
    from dexvitac_lib.bodies.glove import fit_calibration
    from dexvitac_lib.sim.replay import sim_glove_calibration
    from dexvitac_lib.sim.sensors import prompted_calibration_recording

    assert sim_glove_calibration(tmp_path, "op1") is None  # a real recording: nominal
    (tmp_path / "sim_episode.json").write_text("{}")
    assert sim_glove_calibration(tmp_path, "op1") == fit_calibration(*prompted_calibration_recording("op1"))
