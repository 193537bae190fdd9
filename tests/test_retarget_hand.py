"""Robot hands (generated URDFs), their couplings in physics, and F_R."""
import numpy as np
import pybullet as p
import pytest

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies import inspire
from dexvitac_lib.bodies.allegro import build_allegro_spec
from dexvitac_lib.bodies.handmodel import (MIN_SOLVER_ITERATIONS, PAD_AREA_M2, PAD_SIZE_M, HandKinematics, SimHand, urdf_text)
from dexvitac_lib.retarget.ik import HUMAN_TO_ROBOT_R, HandRetargeter, IKConfig, human_to_robot_targets, scale_targets
from dexvitac_lib.bodies.inspire import build_inspire_spec
from dexvitac_lib.bodies.pinch import pad_pairs, pinch_feasibility

SPECS = {"inspire": build_inspire_spec, "allegro": build_allegro_spec}


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=c)
    # 1 kHz like the rig; the robot hand's gear couplings need MIN_SOLVER_ITERATIONS
    p.setPhysicsEngineParameter(fixedTimeStep=1e-3, numSolverIterations=MIN_SOLVER_ITERATIONS,
                                physicsClientId=c)
    yield c
    p.disconnect(c)


def test_inspire_spec_matches_published_facts():
    spec = build_inspire_spec()
    assert len(spec.actuators) == 6 and len(spec.movable) == 12
    lo, hi = spec.actuator_limits()
    np.testing.assert_allclose(lo, 0.0)
    np.testing.assert_allclose(hi, [1.308, 0.6, 1.47, 1.47, 1.47, 1.47])
    C, b = spec.coupling()
    mov = spec.movable
    a = np.array([0.3, 0.5, 1.0, 0.2, 0.7, 1.4])
    q = dict(zip(mov, C @ a + b))
    assert q["thumb_intermediate"] == pytest.approx(1.334 * 0.5)
    assert q["thumb_distal"] == pytest.approx(0.667 * 0.5)
    assert q["index_intermediate"] == pytest.approx(1.06399 * 1.0 - 0.04545)
    assert q["little_intermediate"] == pytest.approx(1.06399 * 1.4 - 0.04545)
    text = urdf_text(spec)
    assert text.count("<mimic") == 6 and "<mesh" not in text
    assert text == urdf_text(build_inspire_spec())  # deterministic
    assert 0.17 < spec.hand_length_m < 0.20  # adult-hand size
    assert PAD_SIZE_M[0] * PAD_SIZE_M[1] == pytest.approx(PAD_AREA_M2, rel=0.01)


def test_command_conversion_round_trip_and_direction():
    lo, hi = build_inspire_spec().actuator_limits()
    a = np.array([0.4, 0.3, 1.2, 0.1, 0.0, 1.47])
    cmd = inspire.to_command(a)
    # channels: little, ring, middle, index, thumb bend, thumb rotation; 1000 = open
    assert cmd.tolist() == [0, 1000, round(1000 * (1 - 0.1 / 1.47)), round(1000 * (1 - 1.2 / 1.47)),
                            500, round(1000 * (1 - 0.4 / 1.308))]
    np.testing.assert_allclose(inspire.from_command(cmd), a, atol=1.5e-3)
    np.testing.assert_allclose(inspire.from_command(np.full(6, 1000)), lo)
    np.testing.assert_allclose(inspire.from_command(np.zeros(6)), hi)
    with pytest.raises(ConfigError, match="0..1000"):
        inspire.from_command([0, 0, 0, 0, 0, 1001])


@pytest.mark.parametrize("name", SPECS)
def test_numpy_fk_matches_pybullet(client, tmp_path, name):
    spec = SPECS[name]()
    kin = HandKinematics(spec)
    hand = SimHand(client, spec, tmp_path, base_pos=(0.1, -0.2, 0.3),
                   base_quat=p.getQuaternionFromEuler([0.3, -0.5, 1.0]))
    base_pos, base_quat = hand.base_pose()
    R = np.array(p.getMatrixFromQuaternion(base_quat)).reshape(3, 3)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(kin.lower, kin.upper)
        hand.reset(a)
        q = kin.joints_from_actuators(a)
        np.testing.assert_allclose(hand.joint_angles(), q, atol=1e-12)
        frames = kin.pad_frames(q)
        for f, F in zip(spec.fingers, frames):
            pos, quat = hand.pad_frame(f)
            np.testing.assert_allclose(pos, np.asarray(base_pos) + R @ F[:3, 3], atol=1e-6)
            np.testing.assert_allclose(np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3), R @ F[:3, :3],
                                       atol=2e-5)  # PyBullet stores link poses in float32


def test_jacobian_matches_finite_differences():
    kin = HandKinematics(build_inspire_spec())
    a = np.array([0.7, 0.3, 0.5, 0.9, 1.1, 0.2])
    tips, J = kin.fingertips_and_jacobian(a)
    eps = 1e-6
    num = np.column_stack([(kin.fingertips_and_jacobian(a + eps * e)[0] - tips).ravel() / eps for e in np.eye(6)])
    np.testing.assert_allclose(J, num, atol=1e-5)


def _press_pads(hand, force_n):
    for f in hand.spec.fingers:
        pos, quat = hand.pad_frame(f)
        normal = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
        p.applyExternalForce(hand.body, hand.pad_link[f], (-force_n * normal).tolist(), pos.tolist(),
                             p.WORLD_FRAME, physicsClientId=hand.client)


def test_couplings_hold_in_physics_under_load(client, tmp_path):
    """5 N pushed into every pad at once (half the RH56's ~10 N fingertip force) at random
    postures, gravity on, 1 kHz: every coupling within 0.01 rad once the move settles."""
    spec = build_inspire_spec()
    hand = SimHand(client, spec, tmp_path, self_collision=False)
    rng = np.random.default_rng(1)
    worst, sag = 0.0, 0.0
    for _ in range(4):
        a = rng.uniform(*spec.actuator_limits())
        hand.set_actuator_targets(a)
        for step in range(300):
            _press_pads(hand, 5.0)
            p.stepSimulation(physicsClientId=client)
            if step >= 100:
                worst = max(worst, np.abs(hand.coupling_error()).max())
        sag = max(sag, np.abs(hand.actuators() - a).max())
    assert worst < 0.01
    # the load is real: it pushes the actuators off their targets (up to 2.9e-4 rad with the
    # vendor thumb geometry; without the load every actuator holds its target within 1e-5)
    assert sag > 1e-4


def test_couplings_hold_in_a_squeezed_pinch(client, tmp_path):
    """Thumb pressed against the index finger (self-contact) with the actuators commanded
    0.15 rad past the touching posture: the couplings hold within 0.01 rad."""
    spec = build_inspire_spec()
    r = HandRetargeter(spec)
    kin = r.kin
    best = (np.inf, None)
    for flex in np.linspace(0.3, 1.4, 12):  # thumb pad onto the index pad, index flexed by `flex`
        tg = kin.fingertips(kin.joints_from_actuators(np.array([0, 0, flex, 0, 0, 0])))
        tg[0] = tg[1]
        r.reset()
        for _ in range(5):
            a, got, _, _ = r.solve(tg)
        best = min(best, (np.linalg.norm(got[0] - got[1]), a), key=lambda x: x[0])
    gap, a = best
    assert gap < 0.01  # a pinch posture exists (pad centres within 10 mm)
    hand = SimHand(client, spec, tmp_path)
    hand.reset(a)
    squeeze = np.minimum(a + np.array([0, 0.15, 0.15, 0, 0, 0]), r.hi)
    hand.set_actuator_targets(squeeze)
    worst, contact = 0.0, 0
    for step in range(400):
        p.stepSimulation(physicsClientId=client)
        contact += len(p.getContactPoints(hand.body, hand.body, physicsClientId=client)) > 0
        if step >= 50:
            worst = max(worst, np.abs(hand.coupling_error()).max())
    assert contact > 100  # the fingers really press on each other
    assert worst < 0.01


def test_couplings_exact_without_load_and_offset_applied(client, tmp_path):
    spec = build_inspire_spec()
    hand = SimHand(client, spec, tmp_path, self_collision=False)
    p.setGravity(0, 0, 0, physicsClientId=client)
    hand.set_actuator_targets(np.array([0.5, 0.4, 1.0, 0.5, 0.3, 1.2]))
    for _ in range(500):
        p.stepSimulation(physicsClientId=client)
    assert np.abs(hand.coupling_error()).max() < 1e-3
    q = dict(zip(spec.movable, hand.joint_angles()))
    assert q["index_proximal"] == pytest.approx(1.0, abs=0.02)
    assert q["ring_intermediate"] == pytest.approx(1.06399 * q["ring_proximal"] - 0.04545, abs=1e-3)


def test_weak_solver_warns(tmp_path):
    c = p.connect(p.DIRECT)
    try:
        p.setPhysicsEngineParameter(numSolverIterations=50, physicsClientId=c)
        with pytest.warns(UserWarning, match="numSolverIterations=50"):
            SimHand(c, build_inspire_spec(), tmp_path)
    finally:
        p.disconnect(c)


def _smooth_actuators(kin, n, rng):
    t = np.arange(n) / 60.0
    ph, fr = rng.uniform(0, 2 * np.pi, len(kin.lower)), rng.uniform(0.2, 0.8, len(kin.lower))
    return kin.lower + (kin.upper - kin.lower) * (0.5 + 0.5 * np.sin(2 * np.pi * fr * t[:, None] + ph))


@pytest.mark.parametrize("name", SPECS)
def test_ik_recovers_reachable_targets(name):
    spec = SPECS[name]()
    r = HandRetargeter(spec)
    a_true = _smooth_actuators(r.kin, 200, np.random.default_rng(2))
    targets = np.array([r.kin.fingertips(r.kin.joints_from_actuators(a)) for a in a_true])
    res = r.retarget(targets)
    assert res.actuators.shape == (200, len(spec.actuators)) and res.tip_err_mm.shape == (200, len(spec.fingers))
    assert np.percentile(res.tip_err_mm[10:], 99) < 0.5  # mm, after the first frames converge


@pytest.mark.parametrize("name", SPECS)
def test_ik_respects_limits_and_counts_hits(name):
    spec = SPECS[name]()
    r = HandRetargeter(spec)
    rng = np.random.default_rng(3)
    # far outside the workspace: fingertips ~40 cm beyond the fingers
    targets = rng.normal(0, 0.05, (50, len(spec.fingers), 3)) + np.array([0.0, 0.0, 0.6])
    res = r.retarget(targets)
    assert np.all(res.actuators >= r.lo - 1e-12) and np.all(res.actuators <= r.hi + 1e-12)
    assert res.limit_hits.sum() > 0
    assert np.all(res.tip_err_mm > 10)


def test_ik_smoothness_and_dropout_hold():
    spec = build_inspire_spec()
    a_true = _smooth_actuators(HandKinematics(spec), 100, np.random.default_rng(4))
    kin = HandKinematics(spec)
    targets = np.array([kin.fingertips(kin.joints_from_actuators(a)) for a in a_true])
    targets += np.random.default_rng(5).normal(0, 0.002, targets.shape)
    targets[40:43] = np.nan  # glove dropout
    rough = HandRetargeter(spec, IKConfig(smooth=1e-9)).retarget(targets)
    smooth = HandRetargeter(spec, IKConfig(smooth=1e-4)).retarget(targets)
    assert smooth.held[40:43].all() and not smooth.held[:40].any()
    np.testing.assert_array_equal(smooth.actuators[40:43], smooth.actuators[[39, 39, 39]])
    jerk = lambda x: np.abs(np.diff(x.actuators, axis=0)).mean()
    assert jerk(smooth) < jerk(rough)


def test_scale_and_bad_input():
    spec = build_inspire_spec()
    tips = np.ones((2, 5, 3))
    np.testing.assert_allclose(scale_targets(tips, 2 * spec.hand_length_m, spec), 0.5)
    with pytest.raises(ConfigError):
        scale_targets(tips, 0.0, spec)
    with pytest.raises(ConfigError, match=r"\(N, 5, 3\)"):
        HandRetargeter(spec).retarget(np.zeros((3, 4, 3)))
    with pytest.raises(ConfigError):
        IKConfig(damping=0, smooth=0)


def test_human_frame_conversion():
    assert np.linalg.det(HUMAN_TO_ROBOT_R) == pytest.approx(1.0)
    spec = build_allegro_spec()  # 4 fingers: the little finger is dropped
    human = np.zeros((1, 5, 3))
    human[0, :, 0] = [0.10, 0.18, 0.19, 0.18, 0.16]  # distal
    human[0, 1, 2] = -0.02  # index tip 2 cm palmar (human -z)
    out = human_to_robot_targets(human, 0.19, spec)
    k = spec.hand_length_m / 0.19
    assert out.shape == (1, 4, 3)
    np.testing.assert_allclose(out[0, :, 2], k * np.array([0.10, 0.18, 0.19, 0.18]))  # -> robot +z
    assert out[0, 1, 0] == pytest.approx(0.02 * k)  # palmar -> robot +x
    with pytest.raises(ConfigError, match="covering"):
        human_to_robot_targets(human[:, :3], 0.19, spec)


def test_only_f_r_changes_between_hands():
    """Same fingertip targets (shared fingers), two hands: one solver, different outputs."""
    ins, alg = build_inspire_spec(), build_allegro_spec()
    r_ins = HandRetargeter(ins)
    a = _smooth_actuators(r_ins.kin, 30, np.random.default_rng(6))
    tips = np.array([r_ins.kin.fingertips(r_ins.kin.joints_from_actuators(x)) for x in a])
    keep = [ins.fingers.index(f) for f in alg.fingers]
    res = HandRetargeter(alg).retarget(scale_targets(tips[:, keep], ins.hand_length_m, alg))
    assert res.actuators.shape == (30, 16)
    assert np.median(res.tip_err_mm) < 15  # a different hand, near the same (scaled) fingertips


def test_inspire_thumb_pad_meets_the_index_pad():
    """The vendor thumb chain lets the thumb pad touch the index pad (centres < 5 mm) with
    the pad normals > 75 deg apart (82 deg on the default grid; the earlier grid-picked
    thumb reached 66 deg); the measure refuses a pinch it cannot define."""
    spec = build_inspire_spec()
    r = pinch_feasibility(spec, "index", steps=15)
    assert r.min_distance_mm < 5.0 and r.distance_at_best_mm <= r.within_mm
    assert 75.0 < r.best_angle_deg <= 180.0
    kin = HandKinematics(spec)
    d, ang = pad_pairs(kin, np.array([r.actuators_at_best]), "index")
    assert d[0] * 1e3 == pytest.approx(r.distance_at_best_mm) and ang[0] == pytest.approx(r.best_angle_deg)
    with pytest.raises(ConfigError, match="pinch needs"):
        pinch_feasibility(spec, "thumb")
    with pytest.raises(ConfigError, match="no actuator"):
        pinch_feasibility(build_allegro_spec(), "index")
