"""The simulated robot platform (arm + hand + pads + wrist camera) and open-loop replay."""
import json

import numpy as np
import pandas as pd
import pybullet as p
import pytest

from dexvitac_lib.bodies.arm_ik import ArmIK
from dexvitac_lib.bodies.handmodel import MIN_SOLVER_ITERATIONS
from dexvitac_lib.sim import world
from dexvitac_lib.sim.replay import replay_episode, success_table
from dexvitac_lib.sim.robot import RobotPlatform, arm_base_pose
from dexvitac_lib.io.streams import STREAMS, TACTILE_SHAPE


@pytest.fixture
def client():
    c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
    yield c
    world.disconnect(c)


def _angle_to_middle_deg(plat: RobotPlatform) -> float:
    pos, quat = plat.camera_pose()
    axis = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
    tip = plat.hand.pad_frame("middle")[0] - pos
    return float(np.degrees(np.arccos(np.clip(axis @ tip / np.linalg.norm(tip), -1, 1))))


@pytest.mark.parametrize("robot", ["inspire_xarm6", "inspire_panda"])
def test_wrist_camera_aims_at_middle_fingertip_over_the_hand_range(client, robot, tmp_path):
    """In physics (the hand held on the flange by its constraint, couplings by gears): the
    optical axis passes within 12 deg of the middle fingertip for every closure of the
    fingers (thumb open, so the fingers can close fully without meeting it)."""
    plat = RobotPlatform(client, robot, tmp_path)
    q_arm = np.clip(np.random.default_rng(3).uniform(-0.6, 0.6, len(plat.joints)), plat.lower, plat.upper)
    lo, hi = plat.kin.lower, plat.kin.upper
    fingers = [plat.spec.actuators.index(a) for a in plat.spec.actuators if not a.startswith("thumb")]
    for frac in np.linspace(0.0, 1.0, 5):
        a = lo.copy()
        a[fingers] += frac * (hi - lo)[fingers]
        plat.reset(q_arm, a)
        for _ in range(150):
            plat.step()
        assert _angle_to_middle_deg(plat) < 12.0, frac
        # below the wrist: on the palm side of the hand base, behind the wrist
        bpos, bquat = plat.hand.base_pose()
        R = np.asarray(p.getMatrixFromQuaternion(bquat)).reshape(3, 3)
        local = R.T @ (plat.camera_pose()[0] - bpos)
        assert local[0] > 0.03 and local[2] < 0
        assert np.abs(plat.hand.coupling_error()).max() < 0.01
    # the hand rides on the flange
    fpos, fquat = plat.flange_pose_world()
    mount = p.multiplyTransforms(fpos.tolist(), fquat.tolist(), plat.robot.mount_pos, plat.robot.mount_quat)[0]
    assert np.linalg.norm(np.asarray(mount) - plat.hand.base_pose()[0]) < 1e-3
    plat.close()


def test_robot_pads_read_contact_in_the_stream_contract(client, tmp_path):
    """A static block pressed 1 mm into the index pad: only that pad feels it (the
    robot's links are in the hand collision group the tactile rays skip), and the 60 Hz
    observation carries it in the tactile message layout."""
    plat = RobotPlatform(client, "inspire_xarm6", tmp_path)
    plat.reset(np.zeros(len(plat.joints)), plat.kin.lower)
    for _ in range(50):
        plat.step()
    assert plat.touch().max() == 0.0
    pos, quat = plat.hand.pad_frame("index")
    n = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
    half = (0.012, 0.005, 0.01)  # narrower than the finger spacing
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    p.createMultiBody(0.0, col, -1, (pos + n * (half[2] - 0.001)).tolist(), quat.tolist(), physicsClientId=client)
    for _ in range(40):
        plat.step()
    touch = plat.touch()
    assert touch[1] > 0.5 and np.delete(touch, 1).max() == 0.0
    obs = plat.observe()
    tac = obs["tactile"].data
    assert set(tac) == set(STREAMS["tactile"].fields)
    assert tac["raw"].shape == TACTILE_SHAPE and tac["raw"].dtype == np.uint16
    assert tac["force"][1].sum() > tac["force"][2].sum() + 5.0  # well above the board's bias and noise
    pose = obs["pose"].data
    np.testing.assert_allclose(pose["position"], plat.ee_pose()[0])
    assert set(pose) == set(STREAMS["pose"].fields)


def test_act_moves_the_end_effector_to_the_commanded_pose(client, tmp_path):
    from dexvitac_lib.sim.robot import RobotAction

    plat = RobotPlatform(client, "inspire_xarm6", tmp_path)
    plat.reset(np.array([0.0, -0.3, -0.6, 0.0, 0.9, 0.0]), plat.kin.lower)
    pos, quat = plat.ee_pose()
    goal = pos + np.array([0.03, -0.02, 0.02])
    plat.act(RobotAction(goal, quat, plat.kin.lower + 0.3))
    for _ in range(600):
        plat.step()
    assert np.linalg.norm(plat.ee_pose()[0] - goal) < 2e-3
    np.testing.assert_allclose(plat.hand.actuators(), plat.kin.lower + 0.3, atol=0.02)
    plat.close()


def _fruit_episode(tmp_path, press: bool):
    """A fruit scene (sidecar as the rig writes it) and a 1 s trajectory that hovers
    over fruit 0 or comes down pressing the palm 2 cm into it."""
    from dexvitac_lib.bodies.robots import get_robot
    from dexvitac_lib.sim.rig import _jsonable, _make_task, _rng
    from dexvitac_lib.sim.tasks.fruit import FRUIT_RADIUS_M

    seed = 11
    task = _make_task("fruit", _rng(seed, "task"), "op1")
    bag = tmp_path / "bag"
    bag.mkdir(exist_ok=True)
    (bag / "sim_episode.json").write_text(json.dumps({"task": "fruit", "seed": seed, "operator": "op1",
                                                      "hidden": _jsonable(task.hidden), "success": False}))
    robot = get_robot("inspire_xarm6")
    bpos, _ = arm_base_pose(robot)
    top = np.r_[task.fruit_xy[0], 2 * FRUIT_RADIUS_M] - bpos  # fruit top, arm base frame
    # palm down (hand +x = -z world), fingers along +x world: flange = hand base - 5 mm
    R = np.column_stack([[0, 0, -1], [0, 1, 0], [1, 0, 0]]).astype(float)
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(R).as_quat()
    palm = np.array([0.015, 0.0, 0.044])  # centre of the palm's face, hand base frame
    t = np.linspace(0, 1.0, 61)
    # palm face height above the fruit's top: stays at 8 cm, or comes down to -2 cm by 0.6 s
    height = 0.08 - (0.10 if press else 0.0) * np.clip(t / 0.6, 0, 1)
    flange = (top - R @ palm - R @ np.asarray(robot.mount_pos))[None] + height[:, None] * [0, 0, 1]
    c = p.connect(p.DIRECT)
    ik = ArmIK(c, robot.arm_urdf, robot.ee_link)
    q0 = ik.solve(np.repeat(flange[:1], 10, 0), np.repeat(quat[None], 10, 0)).q[-1]
    res = ik.solve(flange, np.repeat(quat[None], len(t), 0), q0=q0)
    p.disconnect(c)
    assert res.pos_err_mm.max() < 1.0
    q = res.q
    df = pd.DataFrame({"t_anchor_ns": (t * 1e9).astype(np.int64)})
    for i, name in enumerate(("thumb_yaw", "thumb_pitch", "index", "middle", "ring", "little")):
        df[f"hand_{name}"] = 0.0
    for j in range(q.shape[1]):
        df[f"arm_j{j + 1}"] = q[:, j]
    out = tmp_path / ("press" if press else "hover")
    out.mkdir()
    df.to_parquet(out / "retargeted.parquet")
    return out, bag


def test_replay_outcome_is_decided_by_physics(tmp_path):
    """Same scene, same judge: hovering over a fruit leaves it untouched; pressing the
    palm 10 cm into it crushes it on the stiff arm (its hidden threshold is exceeded by
    the contact force), while the compliant arm (admittance on the wrist force) yields."""
    stiff = {"hand_servo": None, "admittance": None}
    results = []
    for press in (False, True):
        rt, bag = _fruit_episode(tmp_path, press)
        results.append(replay_episode(rt, bag, robot="inspire_xarm6", controllers=stiff))
    hover, pressed = results
    assert hover["task"] == "fruit" and hover["steps"] == 1000
    assert not hover["success"] and "crushed" not in hover["reason"]
    assert not pressed["success"] and pressed["reason"].startswith("fruit 0 crushed")
    table = success_table(results)
    assert table == {"fruit": {"episodes": 2, "robot_success": 0, "human_success": 0}}
    compliant = replay_episode(rt, bag, robot="inspire_xarm6")
    assert "crushed" not in compliant["reason"], compliant["reason"]
