"""The robot's low-level control (issue #12): the hand's force limit holds, the arm's
admittance keeps a press inside a force band."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from dexvitac_lib.bodies.handmodel import MIN_SOLVER_ITERATIONS
from dexvitac_lib.sim import world
from dexvitac_lib.sim.robot import FINGER_ACTUATOR, AdmittanceConfig, HandServoConfig, RobotPlatform
from dexvitac_lib.sim.tasks.base import LowPass, make_box
from dexvitac_lib.io.streams import FINGERS

MARGIN = 0.15
"""Allowed excess over the threshold of the 20 ms low-passed pad force (the tasks judge
forces low-passed so; single 1 ms solver steps at impact reach ~2x, as the real hand's
overshoot at speed does)."""


def close_on_block(servo, finger: str, tmp_path) -> tuple[float, float, int]:
    """Close one finger at full command onto a rigid block placed at 45 % of its travel;
    returns (peak low-passed pad force N, threshold N at the pad, last force reading)."""
    c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
    try:
        plat = RobotPlatform(c, "inspire_xarm6", tmp_path, hand_servo=servo)
        q, lo, hi = plat.arm_angles(), plat.kin.lower, plat.kin.upper
        i = plat.spec.actuators.index(FINGER_ACTUATOR[finger])
        a = lo.copy()
        a[i] = lo[i] + 0.45 * (hi[i] - lo[i])
        plat.hand.reset(a)
        pos, quat = plat.hand.pad_frame(finger)
        normal = np.array(p.getMatrixFromQuaternion(quat.tolist())).reshape(3, 3)[:, 2]
        plat.reset(q, lo)
        make_box(c, (0.01, 0.01, 0.01), pos + normal * 0.0095, quat)  # face 0.5 mm beyond the pad
        lp, peak = LowPass(), 0.0
        for k in range(1500):
            cmd = lo.copy()
            cmd[i] = lo[i] + (hi[i] - lo[i]) * min(1.0, k / 300)  # a 0.3 s full close
            plat.control_step(q, cmd)
            peak = max(peak, lp(float(plat.touch()[FINGERS.index(finger)])))
        threshold = float(plat.force_set[i] * plat.n_per_unit[i]) if plat.force_set is not None else np.inf
        reading = int(plat.hand_force_readings()[i])
        plat.close()
    finally:
        world.disconnect(c)
    return peak, threshold, reading


@pytest.mark.parametrize("finger", ["index", "thumb"])
def test_force_limit_holds_against_a_rigid_block(finger, tmp_path):
    peak, threshold, reading = close_on_block(HandServoConfig(force_set=400), finger, tmp_path)
    assert 0.3 * threshold < peak <= (1 + MARGIN) * threshold, (peak, threshold)
    assert reading == 400  # the drive sits at its threshold, as FORCE_ACT reports it
    stiff, _, _ = close_on_block(None, finger, tmp_path)  # the legacy servo: no limit
    assert stiff > (1 + MARGIN) * threshold, stiff


BAND_N = (1.0, 9.0)
"""The press must hold inside erasing's widest force band (its hidden band lies in
[1.0-1.6, 7-9] N)."""


def press_board(admittance, board_offset_m: float, tmp_path) -> tuple[float, float]:
    """Lower the flange 5.5 cm in 0.8 s (to 2.5 cm below first contact with the nominal
    board) onto a rigid board raised by ``board_offset_m``, hold 0.7 s; returns (mean
    wrist force over the last 0.3 s, peak), N, both 20 ms low-passed."""
    from dexvitac_lib.sim.env import START_EE

    c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
    try:
        plat = RobotPlatform(c, "inspire_xarm6", tmp_path, hand_servo=HandServoConfig(), admittance=admittance)
        pos, quat = (np.array(v) for v in START_EE["erasing"])
        q = q0 = plat.solve_ik(pos, quat).q[0]
        a = plat.kin.lower + 0.2 * (plat.kin.upper - plat.kin.lower)
        plat.reset(q0, a)
        boxes = [p.getAABB(plat.hand.body, link, physicsClientId=c) for link in range(-1, p.getNumJoints(plat.hand.body, physicsClientId=c))]
        low = min(boxes, key=lambda b: b[0][2])
        xy = (np.array(low[0][:2]) + np.array(low[1][:2])) / 2
        top = low[0][2] - 0.03 + board_offset_m  # the nominal board 3 cm below the hand's lowest point
        make_box(c, (0.04, 0.05, 0.01), [xy[0], xy[1], top - 0.01])
        lp, force = LowPass(), []
        for k in range(1500):
            if k % 17 == 0:  # a 60 Hz pose command, as the policy's
                q = plat.solve_ik(pos - [0.0, 0.0, 0.055 * min(1.0, k / 800)], quat, q0=q0).q[0]
            plat.control_step(q, a)
            force.append(lp(float(np.linalg.norm(plat.contact_force()))))
        plat.close()
    finally:
        world.disconnect(c)
    return float(np.mean(force[-300:])), float(np.max(force))


def test_admittance_keeps_a_press_in_band_on_boards_of_different_heights(tmp_path):
    held = {}
    for offset in (-0.015, 0.0, 0.015):  # 10, 25 and 40 mm past first contact
        held[offset], _ = press_board(AdmittanceConfig(), offset, tmp_path)
        assert BAND_N[0] <= held[offset] <= BAND_N[1], (offset, held)
    stiff, _ = press_board(None, 0.015, tmp_path)  # the stiff arm on the highest board
    assert stiff > BAND_N[1], stiff


def test_free_hand_reads_no_load(tmp_path):
    """In free air the compliant servo settles: its drives read ~0 (before the linkage
    lag, the compliance fed back the drive's own torque unfiltered and the drives chattered
    between +- their limit, FORCE_ACT 400 with nothing touched)."""
    c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
    try:
        plat = RobotPlatform(c, "inspire_xarm6", tmp_path, hand_servo=HandServoConfig())
        q, lo, hi = plat.arm_angles(), plat.kin.lower, plat.kin.upper
        a = lo + 0.3 * (hi - lo)
        plat.reset(q, a)
        readings = []
        for _ in range(300):
            plat.control_step(q, a)
            readings.append(plat.hand_force_readings())
        plat.close()
    finally:
        world.disconnect(c)
    assert np.max(readings[100:]) < 40, np.max(readings[100:], axis=0)  # < 0.3 N at the index


def test_force_loop_reaches_and_holds_a_target_short_of_the_position_command(tmp_path):
    """A grasp target (thumb and index) on an index commanded 5 % of its travel short of a
    rigid block: the FTF loop closes the pad onto the block and holds the target."""
    c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
    try:
        plat = RobotPlatform(c, "inspire_xarm6", tmp_path, hand_servo=HandServoConfig())
        q, lo, hi = plat.arm_angles(), plat.kin.lower, plat.kin.upper
        i = plat.spec.actuators.index(FINGER_ACTUATOR["index"])
        a = lo.copy()
        a[i] = lo[i] + 0.45 * (hi[i] - lo[i])
        plat.hand.reset(a)
        pos, quat = plat.hand.pad_frame("index")
        normal = np.array(p.getMatrixFromQuaternion(quat.tolist())).reshape(3, 3)[:, 2]
        plat.reset(q, lo)
        make_box(c, (0.01, 0.01, 0.01), pos + normal * 0.0095, quat)  # face 0.5 mm beyond the pad at 45 %
        cmd = lo.copy()
        cmd[i] = lo[i] + 0.40 * (hi[i] - lo[i])
        target = np.array([1.0, 1.5, 0.0, 0.0, 0.0])
        assert plat.is_grasp(target) and not np.any(plat.press_force_ref(target))
        lp, force = LowPass(), []
        for _ in range(1000):
            plat.control_step(q, cmd, target)
            force.append(lp(float(plat.touch()[FINGERS.index("index")])))
        offset = plat._force_offset[i]
        plat.reset(q, lo)  # a new scene set-up: the loop's offsets do not carry over
        reset_offsets = [plat._force_offset.copy(), plat._comp_offset.copy(), plat._arm_offset_q.copy()]
        plat.close()
    finally:
        world.disconnect(c)
    held = np.asarray(force[-300:])
    assert abs(held.mean() - 1.5) < 0.2 and held.max() < 1.5 * 1.15, (held.mean(), held.max())
    assert offset > 0 and not any(np.any(o) for o in reset_offsets)


def test_a_press_target_is_held_by_the_arm_along_the_pad_normals(tmp_path):
    c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
    try:
        plat = RobotPlatform(c, "inspire_xarm6", tmp_path, hand_servo=HandServoConfig(), admittance=AdmittanceConfig())
        n = plat.pad_normals()
        press = np.array([0.0, 1.0, 2.0, 0.0, 0.0])
        assert not plat.is_grasp(press)
        np.testing.assert_allclose(plat.press_force_ref(press), -(1.0 * n[1] + 2.0 * n[2]))
        plat.close()
    finally:
        world.disconnect(c)
