"""Arm retargeting (Eq. 2-3), R_c2b calibration, arm IK, the robot registry."""
import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.retarget import get_robot, robot_names
from dexvitac_lib.bodies.arm_ik import ArmIK
from dexvitac_lib.retarget.arm import (CalibrationError, calibrate_r_c2b, incremental_ee_poses, simulate_calibration_strokes)


def _angle_deg(A, B):
    return float(np.degrees((Rotation.from_matrix(A) * Rotation.from_matrix(B).inv()).magnitude()))


def test_incremental_poses_eq2_eq3():
    rng = np.random.default_rng(0)
    R_c2b = Rotation.random(random_state=1).as_matrix()
    p_cam = rng.normal(0, 0.1, (20, 3))
    p_cam[0] = 0
    R_cam = Rotation.random(20, random_state=2).as_matrix()
    R_cam[0] = np.eye(3)
    p0, R0 = np.array([0.4, 0.0, 0.3]), Rotation.random(random_state=3).as_matrix()
    p_ee, R_ee = incremental_ee_poses(p_cam, R_cam, p0, R0, R_c2b)
    np.testing.assert_allclose(p_ee[5], p0 + R_c2b @ p_cam[5])  # Eq. 2, frame by frame
    np.testing.assert_allclose(p_ee[0], p0)
    np.testing.assert_allclose(R_ee[0], R0, atol=1e-12)  # no jump at t = 0
    # the rotation increment seen in {cam} appears in {base} about the mapped axis
    np.testing.assert_allclose(R_ee[7] @ R0.T, R_c2b @ R_cam[7] @ R_c2b.T, atol=1e-12)
    _, R_lit = incremental_ee_poses(p_cam, R_cam, p0, R0, R_c2b, literal=True)
    np.testing.assert_allclose(R_lit[7], R_c2b @ R_cam[7] @ R0, atol=1e-12)  # as printed
    assert _angle_deg(R_lit[0], R0) > 1  # ... which jumps at t = 0 unless R_c2b = I
    with pytest.raises(ConfigError):
        incremental_ee_poses(p_cam, R_cam[:3], p0, R0, R_c2b)


def test_calibration_recovers_random_rotations_within_1_deg():
    """Realistic strokes: 20 cm each, minimum-jerk speed, 3 mm tremor, T265 noise 1 mm,
    each stroke's line 0.3 deg (per component, 1 sigma) off its base axis."""
    rng = np.random.default_rng(7)
    errs = []
    for k in range(20):
        R = Rotation.random(random_state=100 + k).as_matrix()
        cal = calibrate_r_c2b(simulate_calibration_strokes(R, rng))
        assert np.linalg.det(cal.R_c2b) == pytest.approx(1.0)
        errs.append(_angle_deg(cal.R_c2b, R))
        assert cal.residual_mm < 5 and cal.residual_deg.max() < 2
    assert max(errs) < 1.0


def test_degenerate_calibration_refused():
    rng = np.random.default_rng(8)
    R = Rotation.random(random_state=9).as_matrix()
    good = simulate_calibration_strokes(R, rng)
    short = dict(good, y=simulate_calibration_strokes(R, rng, travel_m=0.02)["y"])
    with pytest.raises(CalibrationError, match="axis y: moved only"):
        calibrate_r_c2b(short)
    with pytest.raises(CalibrationError, match="strokes x and z are nearly colinear"):
        calibrate_r_c2b(dict(good, z=good["x"] + 0.01))
    with pytest.raises(CalibrationError, match="left-handed"):
        calibrate_r_c2b(dict(good, z=good["z"][::-1]))
    with pytest.raises(CalibrationError, match="no stroke recorded for axis z"):
        calibrate_r_c2b({"x": good["x"], "y": good["y"]})
    t = np.linspace(0, 2 * np.pi, 90)[:, None]
    circle = 0.1 * np.hstack([np.cos(t), np.sin(t), 0 * t]) @ R
    with pytest.raises(CalibrationError, match="axis x: the motion is not a straight line"):
        calibrate_r_c2b(dict(good, x=circle))
    nan = good["x"].copy()
    nan[10] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        calibrate_r_c2b(dict(good, x=nan))
    # three distinct but coplanar strokes
    e = np.array([[1, 0, 0], [0, 1, 0], [np.sqrt(0.5), -np.sqrt(0.5), 0]])
    s = np.linspace(0, 0.2, 60)[:, None]
    flat = {a: (s * e[i]) @ R for i, a in enumerate("xyz")}
    with pytest.raises(CalibrationError):
        calibrate_r_c2b(flat)


@pytest.fixture(scope="module")
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


@pytest.mark.parametrize("robot", ["inspire_xarm6", "inspire_panda"])
def test_arm_ik_tracks_and_flags_unreachable(client, robot):
    cfg = get_robot(robot)
    ik = ArmIK(client, cfg.arm_urdf, cfg.ee_link)
    q0 = {"link6": np.array([0, -0.4, -0.8, 0, 1.2, 0]),
          "panda_link8": np.array([0, -0.3, 0, -2.0, 0, 1.8, 0.8])}[cfg.ee_link]
    pos, quat = ik.fk(q0)
    # Eq. 2-3 with a 10 cm stroke along camera x, then a target 3 m away
    R_c2b = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    p_cam = np.linspace(0, 0.1, 20)[:, None] * np.array([1.0, 0, 0])
    R_cam = Rotation.from_euler("x", np.linspace(0, 20, 20)[:, None], degrees=True).as_matrix()
    p_ee, R_ee = incremental_ee_poses(p_cam, R_cam, pos, Rotation.from_quat(quat).as_matrix(), R_c2b)
    p_ee = np.vstack([p_ee, [3.0, 0.0, 0.5]])
    q_ee = np.vstack([Rotation.from_matrix(R_ee).as_quat(), quat])
    res = ik.solve(p_ee, q_ee, q0=q0)
    assert np.all(res.q >= ik.lower - 1e-9) and np.all(res.q <= ik.upper + 1e-9)
    assert res.pos_err_mm[:-1].max() < 2 and res.rot_err_deg[:-1].max() < 1
    assert res.clamped[-1] and res.unreachable[-1] and res.n_unreachable == 1


def test_unknown_robot_lists_valid_names():
    assert {"inspire_xarm6", "inspire_panda", "allegro_xarm6"} <= set(robot_names())
    with pytest.raises(ConfigError) as e:
        get_robot("shadow_ur5")
    for name in robot_names():
        assert name in str(e.value)
    cfg = get_robot("allegro_xarm6")
    assert cfg.hand().name.startswith("allegro") and cfg.arm_urdf.endswith("xarm6_robot.urdf")
