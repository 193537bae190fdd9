"""The four task scenes: hidden parameters, and success checks that decide from physics.

Probe-driven tests: simple bodies moved by constraints (a two-jaw gripper, a wiping pad)
play a scripted success and scripted failures of each task; the check must tell them
apart. Then the demonstrator runs with the real HumanHand for short episodes and the
outcome must be the one the physics recorded (not asserted success).
"""
from __future__ import annotations

import json

import numpy as np
import pybullet as p
import pytest

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.sim import world
from dexvitac_lib.sim.tasks import TASKS
from dexvitac_lib.sim.tasks.base import quat_from_euler
from dexvitac_lib.sim.tasks.erasing import Erasing
from dexvitac_lib.sim.tasks.fruit import FRUIT_RADIUS_M, Fruit
from dexvitac_lib.sim.tasks.insertion import MARKER_LENGTH_M, Insertion
from dexvitac_lib.sim.tasks.pipetting import Pipetting


# --------------------------------------------------------------------------- probes
class ProbeGripper:
    """A two-jaw probe: a box base held by a constraint and two prismatic jaws along its
    local y, force-limited (a squeeze of ``force`` N per jaw)."""

    def __init__(self, client, pos, quat=(0, 0, 0, 1), gap=0.06, jaw_half=(0.008, 0.004, 0.02), drop=0.03):
        self.c = client
        base = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.01, gap / 2 + 0.02, 0.006], physicsClientId=client)
        jaw = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(jaw_half), physicsClientId=client)
        self.body = p.createMultiBody(
            0.2, base, -1, list(pos), list(quat), linkMasses=[0.05, 0.05], linkCollisionShapeIndices=[jaw, jaw],
            linkVisualShapeIndices=[-1, -1], linkPositions=[[0, gap / 2, -drop], [0, -gap / 2, -drop]],
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[p.JOINT_PRISMATIC] * 2, linkJointAxis=[[0, -1, 0], [0, 1, 0]], physicsClientId=client)
        for j in (-1, 0, 1):
            p.changeDynamics(self.body, j, lateralFriction=1.5, physicsClientId=client)
        self.cid = p.createConstraint(self.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(pos),
                                      [0, 0, 0, 1], list(quat), physicsClientId=client)
        self.quat = list(quat)
        self.move(pos)
        self.hold_at(0.0)

    def move(self, pos, max_force=300.0):
        p.changeConstraint(self.cid, jointChildPivot=list(pos), jointChildFrameOrientation=self.quat,
                           maxForce=max_force, physicsClientId=self.c)

    def squeeze(self, force):
        p.setJointMotorControlArray(self.body, [0, 1], p.POSITION_CONTROL, targetPositions=[0.05] * 2,
                                    forces=[force] * 2, positionGains=[0.05] * 2, physicsClientId=self.c)

    def hold_at(self, x, force=50.0):
        p.setJointMotorControlArray(self.body, [0, 1], p.POSITION_CONTROL, targetPositions=[x] * 2,
                                    forces=[force] * 2, physicsClientId=self.c)


PAD_MASS = 0.01


def make_pad(client, pos, quat, half=(0.02, 0.015, 0.005)):
    """A wiping pad held by a constraint; pressing = a target below the surface with a
    force-limited constraint."""
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=client)
    body = p.createMultiBody(PAD_MASS, col, -1, list(pos), list(quat), physicsClientId=client)
    p.changeDynamics(body, -1, lateralFriction=0.3, physicsClientId=client)
    cid = p.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(pos), [0, 0, 0, 1],
                             list(quat), physicsClientId=client)
    return body, cid


def run(task, client, seconds, script):
    """Step ``seconds`` of physics, calling ``script(t)`` before each step."""
    for i in range(int(round(seconds * 1000))):
        t = i * 1e-3
        script(t)
        p.stepSimulation(physicsClientId=client)
        task.on_step(client, t)


def fresh(client):
    """An empty world again in the same client (cheaper than reconnecting)."""
    p.resetSimulation(physicsClientId=client)
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    return client


@pytest.fixture
def client():
    c = world.connect()
    yield c
    world.disconnect(c)


# --------------------------------------------------------------------------- API
def test_registry_and_hidden_parameters_are_seeded_and_jsonable():
    assert set(TASKS) == {"pipetting", "erasing", "insertion", "fruit"}
    for name, cls in TASKS.items():
        a, b, c = cls(np.random.default_rng(3)), cls(np.random.default_rng(3)), cls(np.random.default_rng(4))
        assert a.name == name and a.nominal_duration_s > 5
        assert json.dumps(a.hidden) == json.dumps(b.hidden)
        assert json.dumps(a.hidden) != json.dumps(c.hidden)
        assert cls(np.random.default_rng(3), nominal_duration_s=3.0, operator="brisk").duration_s < 3.0
    with pytest.raises(ConfigError):
        Pipetting(np.random.default_rng(0), operator="nobody")
    with pytest.raises(ConfigError):
        Pipetting(np.random.default_rng(0), nominal_duration_s=0.1)


# --------------------------------------------------------------------------- pipetting
def _squeeze_bulb(client, force, release_at=2.0, seed=1):
    fresh(client)
    task = Pipetting(np.random.default_rng(seed))
    task.build(client)
    ax = task.jaw_axis_world()
    yaw = float(np.arctan2(ax[1], ax[0]) - np.pi / 2)
    grip = ProbeGripper(client, task.bulb_pos + [0, 0, 0.03], quat_from_euler(0, 0, yaw), gap=0.05)
    run(task, client, release_at + 0.5, lambda t: grip.squeeze(force) if 0.2 < t < release_at else grip.hold_at(0.0))
    return task


def test_pipetting_window(client):
    h = Pipetting(np.random.default_rng(1)).hidden
    mid = 0.5 * (h["f_lo_n"] + h["f_hi_n"])
    ok, why = _squeeze_bulb(client, mid).outcome()
    assert ok, why
    assert abs(_squeeze_bulb(client, mid).force_n) < 0.05  # released at the end


@pytest.mark.parametrize("factor, word", [(0.5, "nothing drawn"), (1.6, "spilled")])
def test_pipetting_weak_and_over_squeeze_fail(client, factor, word):
    h = Pipetting(np.random.default_rng(1)).hidden
    force = factor * (h["f_lo_n"] if factor < 1 else h["f_hi_n"])
    ok, why = _squeeze_bulb(client, force).outcome()
    assert not ok and word in why


def test_pipetting_too_short_a_hold_draws_nothing(client):
    h = Pipetting(np.random.default_rng(1)).hidden
    task = _squeeze_bulb(client, 0.5 * (h["f_lo_n"] + h["f_hi_n"]), release_at=0.2 + 0.6 * h["hold_s"])
    ok, why = task.outcome()
    assert not ok and "nothing drawn" in why


def test_pipetting_stiffness_changes_the_travel_not_the_force(client):
    """The hidden stiffness: the same squeeze moves a soft bulb's jaws further."""
    ks, travel = [], []
    for seed in (0, 7):
        task = Pipetting(np.random.default_rng(seed))
        task.build(client)
        ax = task.jaw_axis_world()
        grip = ProbeGripper(client, task.bulb_pos + [0, 0, 0.03],
                            quat_from_euler(0, 0, float(np.arctan2(ax[1], ax[0]) - np.pi / 2)), gap=0.05)
        run(task, client, 0.8, lambda t: grip.squeeze(3.0))
        ks.append(task.hidden["stiffness_n_m"])
        travel.append(task.jaw_positions().mean())
        assert task.force_n == pytest.approx(3.0, rel=0.1)
        fresh(client)
    assert travel[0] / travel[1] == pytest.approx(ks[1] / ks[0], rel=0.1)


# --------------------------------------------------------------------------- erasing
def _wipe(client, force, lift=0.0, seed=2):
    fresh(client)
    task = Erasing(np.random.default_rng(seed))
    task.build(client)
    n = task.board_normal
    start = task.ink_world[0] + n * 0.02
    body, cid = make_pad(client, start, task.board_quat)
    path = task.ink_world

    def script(t):
        s = min(max((t - 0.3) / 2.5, 0.0), 1.0)
        x = np.interp(s * (len(path) - 1), np.arange(len(path)), np.arange(len(path)))
        i = int(min(x, len(path) - 2))
        pt = path[i] + (x - i) * (path[i + 1] - path[i])
        depth = -0.01 if lift == 0 else lift
        p.changeConstraint(cid, jointChildPivot=(pt + n * depth).tolist(), jointChildFrameOrientation=task.board_quat.tolist(),
                           maxForce=max(force - PAD_MASS * 9.81, 0.01),  # its weight presses too
                           physicsClientId=client)

    run(task, client, 3.0, script)
    return task


def test_erasing_in_band_erases(client):
    task = _wipe(client, 3.0)
    ok, why = task.outcome()
    assert ok, why
    assert task.coverage >= 0.9


def test_erasing_lifted_off_or_too_light_fails(client):
    ok, why = _wipe(client, 3.0, lift=0.01).outcome()
    assert not ok and "not erased" in why
    h = Erasing(np.random.default_rng(2)).hidden
    ok, why = _wipe(client, 0.5 * h["f_lo_n"]).outcome()
    assert not ok and "not erased" in why


def test_erasing_too_hard_fails(client):
    h = Erasing(np.random.default_rng(2)).hidden
    ok, why = _wipe(client, 1.5 * h["f_hi_n"]).outcome()
    assert not ok and "too hard" in why


def test_erasing_board_pose_varies():
    hs = [Erasing(np.random.default_rng(s)).hidden for s in range(8)]
    assert np.ptp([h["board_height_m"] for h in hs]) > 0.015
    assert np.ptp([h["board_roll_rad"] for h in hs]) > 0.05


# --------------------------------------------------------------------------- insertion
def _place_marker(client, offset_xy, tilt_rad=0.0, seed=3):
    """Stand the marker upright (tilted by ``tilt_rad``) just above the holder at
    ``offset_xy`` from the hole's centre and let it go."""
    fresh(client)
    task = Insertion(np.random.default_rng(seed))
    task.build(client)
    xy = task.holder_xy + np.asarray(offset_xy)
    z = 0.04 + MARKER_LENGTH_M / 2 + 0.005
    p.resetBasePositionAndOrientation(task.marker, [xy[0], xy[1], z], quat_from_euler(tilt_rad, 0, 0).tolist(),
                                      physicsClientId=client)
    run(task, client, 1.5, lambda t: None)
    return task


def test_insertion_success_and_missed_hole(client):
    ok, why = _place_marker(client, (0.0, 0.0)).outcome()
    assert ok, why
    ok, why = _place_marker(client, (0.04, 0.0)).outcome()
    assert not ok and ("missed" in why or "not inserted" in why)


def test_insertion_marker_pose_varies():
    hs = [Insertion(np.random.default_rng(s)).hidden for s in range(8)]
    assert np.ptp([h["marker_yaw_rad"] for h in hs]) > 0.2
    # how deep the marker sits between the fingers: hidden, over the pad's middle half
    depth = [h["grasp_depth_m"] for h in hs]
    assert np.ptp(depth) > 0.004 and all(-0.004 <= d <= 0.004 for d in depth)


# --------------------------------------------------------------------------- fruit
def _pick_fruits(client, force, release_height=0.09, seed=4, n=1):
    fresh(client)
    task = Fruit(np.random.default_rng(seed), n_fruits=n)
    task.build(client)
    above = 0.03 + FRUIT_RADIUS_M
    fruit_xy = task.fruit_xy[0]
    grip = ProbeGripper(client, [fruit_xy[0], fruit_xy[1], above + 0.06], gap=0.075)
    task.set_gripper(grip.body)
    target = np.r_[task.basket_xy, release_height + above]

    def script(t):
        start = np.r_[fruit_xy, above + 0.002]
        if t < 0.5:
            grip.move(np.r_[fruit_xy, above + 0.06 - 0.058 * t / 0.5])
        elif t < 1.0:
            grip.squeeze(force)
        elif t < 2.5:
            s = (t - 1.0) / 1.5
            lift = start + np.array([0, 0, 0.1]) * min(1.0, 3 * s)
            grip.move(lift + (target - start - [0, 0, 0.1]) * max(0.0, (s - 0.33) / 0.67))
        else:
            grip.hold_at(-0.01)

    run(task, client, 3.4, script)
    return task


def test_fruit_gentle_pick_collects(client):
    task = _pick_fruits(client, 1.5)
    ok, why = task.outcome()
    assert ok, why
    assert task.lifted.all()


def test_fruit_crushed(client):
    crush = Fruit(np.random.default_rng(4), n_fruits=1).hidden["crush_n"][0]
    ok, why = _pick_fruits(client, 1.2 * crush).outcome()
    assert not ok and "crushed" in why


def test_fruit_dropped_outside_basket(client):
    task = Fruit(np.random.default_rng(4), n_fruits=1)
    task.build(client)
    xy = task.fruit_xy[0]
    above = 0.03 + FRUIT_RADIUS_M
    grip = ProbeGripper(client, [xy[0], xy[1], above + 0.002], gap=0.075)
    task.set_gripper(grip.body)

    def script(t):
        if t < 0.5:
            grip.squeeze(1.5)
        elif t < 1.2:
            grip.move([xy[0], xy[1], above + 0.002 + 0.1 * (t - 0.5) / 0.7])
        else:
            grip.hold_at(-0.01)  # let go in mid-air, over the table

    run(task, client, 2.0, script)
    ok, why = task.outcome()
    assert task.lifted[0] and not ok and "dropped" in why


def test_fruit_hidden_properties_differ_but_look_alike():
    t = Fruit(np.random.default_rng(5))
    h = t.hidden
    assert len(set(np.round(h["mass_kg"], 4))) == 3 and len(set(np.round(h["crush_n"], 3))) == 3
    soft = np.argsort(h["stiffness_n_m"])
    assert h["crush_n"][soft[0]] < h["crush_n"][soft[-1]] + 1.0  # softer bruises earlier (within noise)


# --------------------------------------------------------------------------- demonstrator + HumanHand
def _demo(name, seed, duration, **kw):
    """Run the scripted demonstrator with the real hand; touch = true pad forces."""
    from dexvitac_lib.bodies.human_hand import HumanHand
    from dexvitac_lib.sim.tasks.base import true_touch

    c = world.connect()
    try:
        task = TASKS[name](np.random.default_rng(seed), operator="average", nominal_duration_s=duration, **kw)
        hand = HumanHand(c)
        task.build(c, hand)
        touch, t, i, peak_touch = np.zeros(5), 0.0, 0, np.zeros(5)
        while not task.done(t):
            cmd = task.command(t, hand, touch)
            assert cmd.joints.shape == (20,) and cmd.wrist_quat.shape == (4,)
            hand.set_wrist_pose(cmd.wrist_pos, cmd.wrist_quat)
            hand.set_joint_targets(cmd.joints)
            p.stepSimulation(physicsClientId=c)
            task.on_step(c, t)
            touch = true_touch(c, hand)
            peak_touch = np.maximum(peak_touch, touch)
            i += 1
            t = i * 1e-3
        return task, task.outcome(), peak_touch
    finally:
        world.disconnect(c)


@pytest.mark.slow
def test_demo_pipetting_outcome_is_the_physics():
    task, (ok, why), touch = _demo("pipetting", 0, 8.0)
    assert touch[0] > 0.3 and touch[1] > 0.3  # thumb and index both pressed the bulb
    assert task.peak_n > 0.5
    assert ok == (task.drawn_at_s is not None and task.spilled_at_s is None), why


@pytest.mark.slow
def test_demo_erasing_outcome_is_the_physics():
    task, (ok, why), touch = _demo("erasing", 0, 8.0)
    assert touch[1:].max() > 0.3 and task.contact_s > 1.0  # the pads wiped the board
    assert ok == (task.coverage >= 0.9 and task.overpress_s <= 0.2), why


@pytest.mark.slow
def test_demo_insertion_outcome_is_the_physics():
    task, (ok, why), touch = _demo("insertion", 0, 10.0)
    assert touch[0] > 0.1 and touch[1] > 0.1  # the marker was pinched
    assert ok == (task.inserted_s >= 0.3), why


@pytest.mark.slow
def test_demo_fruit_outcome_is_the_physics():
    task, (ok, why), touch = _demo("fruit", 0, 8.0, n_fruits=1)
    assert task.peak_n[0] > 0.3 and touch[0] > 0.1  # the fruit was gripped
    assert ok == (bool(task.final_in_basket.all()) and not task.crushed.any() and not task.dropped.any()), why
