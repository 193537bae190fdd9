"""The simulated human hand: joints as agreed, limits, tracking, wrist constraint, frames."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.sim import world
from dexvitac_lib.bodies.human_hand import (HUMAN_JOINTS, JOINT_LIMITS_RAD, PINCH_POSES_DEG, HandParams, HumanHand, build_human_hand_urdf, human_hand_urdf)
from dexvitac_lib.io.streams import ERGONOMICS, ERGONOMICS_RANGE_DEG, FINGERS


@pytest.fixture
def client():
    c = world.connect()
    yield c
    world.disconnect(c)


def step(client: int, n: int) -> None:
    for _ in range(n):
        p.stepSimulation(physicsClientId=client)


def normal_of(quat) -> np.ndarray:
    return Rotation.from_quat(quat).apply([0.0, 0.0, 1.0])


def test_twenty_joints_named_and_ordered_as_agreed(client):
    expected = ["thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp", "thumb_ip"] + [
        f"{f}_{j}" for f in ("index", "middle", "ring", "little") for j in ("mcp_abd", "mcp_flex", "pip", "dip")]
    assert list(HUMAN_JOINTS) == expected
    hand = HumanHand(client)
    assert hand.joint_names == HUMAN_JOINTS
    infos = [p.getJointInfo(hand.body, int(j), physicsClientId=client) for j in hand.joint_index]
    assert [i[1].decode() for i in infos] == expected
    assert all(i[2] == p.JOINT_REVOLUTE for i in infos)
    # Limits in the loaded model are the Manus ergonomics ranges of the matching channel.
    for channel, info in zip(ERGONOMICS, infos):
        lo, hi = np.radians(ERGONOMICS_RANGE_DEG[channel])
        assert info[8] == pytest.approx(lo, abs=1e-5) and info[9] == pytest.approx(hi, abs=1e-5), channel
    assert JOINT_LIMITS_RAD.shape == (20, 2)
    assert set(hand.pad_link) == set(FINGERS)


def test_urdf_is_deterministic_and_scales_with_hand_length(tmp_path, client):
    a = build_human_hand_urdf(HandParams(), tmp_path)
    b = build_human_hand_urdf(HandParams(), tmp_path)
    assert a == b and a.read_text() == human_hand_urdf(HandParams())
    assert build_human_hand_urdf(HandParams(scale=0.17), tmp_path) != a

    def middle_tip_reach(scale: float) -> float:
        hand = HumanHand(client, HandParams(scale=scale), base_pos=(0, 0, 1.0), urdf_dir=tmp_path)
        pos, _ = hand.pad_frame("middle")
        return float(pos[0])  # flat hand: the pad lies along +x from the wrist

    r19, r17 = middle_tip_reach(0.19), middle_tip_reach(0.17)
    assert 0.85 * 0.19 < r19 < 0.19  # the middle pad sits just short of the fingertip
    assert r17 / r19 == pytest.approx(0.17 / 0.19, rel=0.02)


def test_joints_follow_targets_within_limits(client):
    hand = HumanHand(client)
    rng = np.random.default_rng(3)
    lo, hi = JOINT_LIMITS_RAD.T
    target = lo + (hi - lo) * rng.uniform(0.1, 0.9, 20)
    hand.set_joint_targets(target)
    step(client, 600)
    assert np.abs(hand.joint_angles() - target).max() < 0.02
    # Targets beyond the limits are clipped; the joints stay inside.
    hand.set_joint_targets(np.where(rng.random(20) < 0.5, lo - 1.0, hi + 1.0))
    step(client, 600)
    q = hand.joint_angles()
    assert np.all(q >= lo - 0.02) and np.all(q <= hi + 0.02)
    assert np.all(hand.joint_targets() >= lo) and np.all(hand.joint_targets() <= hi)
    with pytest.raises(ValueError):
        hand.set_joint_targets(np.zeros(19))


def test_wrist_follows_constraint_and_meets_the_world_physically(client):
    hand = HumanHand(client, base_pos=(0, 0, 0.3))
    goal_q = Rotation.from_euler("zyx", [30, -20, 10], degrees=True).as_quat()
    hand.set_wrist_pose((0.05, -0.02, 0.35), goal_q)
    step(client, 800)
    pos, quat = hand.wrist_pose()
    assert np.allclose(pos, (0.05, -0.02, 0.35), atol=1e-3)
    assert (Rotation.from_quat(quat) * Rotation.from_quat(goal_q).inv()).magnitude() < 0.01

    # Command the flat hand 5 cm into a table: it is stopped at the surface.
    hand.reset(pos=(0, 0, 0.3), quat=(0, 0, 0, 1))
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.05], physicsClientId=client)
    top = 0.25
    p.createMultiBody(0, shape, -1, [0, 0, top - 0.05], physicsClientId=client)
    step(client, 200)
    lowest_free = min(hand.link_pose(hand.pad_link[f])[0][2] for f in FINGERS)
    hand.set_wrist_pose((0, 0, 0.3 - (lowest_free - top) - 0.05), (0, 0, 0, 1))
    step(client, 1000)
    lowest = min(hand.link_pose(hand.pad_link[f])[0][2] for f in FINGERS)
    assert lowest > top - 0.006  # pad compression, never the commanded 5 cm
    assert np.linalg.norm(hand.wrist_constraint_force()[:3]) > 50.0  # the table pushes back


def test_same_commands_give_identical_state():
    def run() -> tuple[np.ndarray, np.ndarray]:
        c = world.connect()
        try:
            hand = HumanHand(c)
            rng = np.random.default_rng(0)
            for k in range(300):
                if k % 50 == 0:
                    hand.set_joint_targets(rng.uniform(*JOINT_LIMITS_RAD.T))
                    hand.set_wrist_pose(rng.normal(0, 0.02, 3) + (0, 0, 0.3), (0, 0, 0, 1))
                p.stepSimulation(physicsClientId=c)
            return hand.joint_angles(), np.concatenate(hand.wrist_pose())
        finally:
            world.disconnect(c)

    (qa, wa), (qb, wb) = run(), run()
    assert np.array_equal(qa, qb) and np.array_equal(wa, wb)


def test_pad_frames_and_sensor_mounts(client):
    hand = HumanHand(client, base_pos=(0, 0, 0.3))
    wrist, _ = hand.wrist_pose()
    for f in FINGERS[1:]:  # flat hand: finger pads face the palm side (-z), lie distal
        pos, quat = hand.pad_frame(f)
        assert normal_of(quat) @ np.array([0, 0, -1.0]) > 0.99
        assert pos[0] - wrist[0] > 0.1
    with pytest.raises(ValueError):
        hand.pad_frame("pinky")

    # Fisheye: optical axis (+z) through the middle fingertip, image up (-y) dorsal.
    cam, cq = hand.camera_mount_pose()
    r = Rotation.from_quat(cq).as_matrix()
    tip = hand.pad_frame("middle")[0]
    to_tip = (tip - cam) / np.linalg.norm(tip - cam)
    assert np.degrees(np.arccos(np.clip(r[:, 2] @ to_tip, -1, 1))) < 5.0
    assert -r[:, 1] @ np.array([0, 0, 1.0]) > 0.9
    assert cam[2] < wrist[2] and cam[0] < wrist[0]  # below and behind the wrist
    # T265: right-handed, +Y up (dorsal), looking forward (-Z along the fingers).
    _, tq = hand.t265_mount_pose()
    t = Rotation.from_quat(tq).as_matrix()
    assert np.linalg.det(t) == pytest.approx(1.0)
    assert t[:, 1] @ np.array([0, 0, 1.0]) > 0.99 and -t[:, 2] @ np.array([1.0, 0, 0]) > 0.99


@pytest.mark.parametrize("finger", ["index", "middle"])
def test_pinch_pose_brings_thumb_pad_to_finger_pad(client, finger):
    hand = HumanHand(client, base_pos=(0, 0, 0.5))
    hand.reset(q=np.radians(PINCH_POSES_DEG[finger]))
    a, qa = hand.pad_frame("thumb")
    b, qb = hand.pad_frame(finger)
    assert np.linalg.norm(a - b) < 0.004
    assert normal_of(qa) @ normal_of(qb) < -0.6  # the pads face each other


@pytest.mark.parametrize("bad", [dict(scale=0.5), dict(position_gain=0.0), dict(max_torque_nm=(1.0, -1.0, 1.0)),
                                 dict(pad_stiffness=0.0)])
def test_hand_params_are_validated(bad):
    with pytest.raises(ConfigError):
        HandParams(**bad)
