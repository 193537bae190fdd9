"""LongLin-96 pads: true pressure from compliant contact, and the board's sensor model."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.sim import world
from dexvitac_lib.bodies.human_hand import HumanHand
from dexvitac_lib.sim.tactile import (DEFAULT_GEOMETRY, HandPads, TactileSensorConfig, TactileSensorModel, hand_pressure, pad_pressure)
from dexvitac_lib.bodies.pads import PadGeometry
from dexvitac_lib.io.streams import ADC_MAX, FINGERS, NEWTONS_PER_COUNT, PAD_AREA_MM2, TACTILE_SHAPE

PRESSER_MASS = 0.01  # kg
PRESSER_RADIUS = 0.005  # m


def press(client: int, hand: HumanHand, finger: str, force_n: float, offset=(0.0, 0.0), steps: int = 700):
    """Push a 5 mm sphere onto a pad along its normal with a force-limited constraint.

    Returns (true maps (5,8,16), contact normal force on the sphere measured from the
    constraint's reaction and its weight (N), sphere centre in the final pad frame (3,)).
    """
    pos, quat = hand.pad_frame(finger)
    rot = Rotation.from_quat(quat)
    n = rot.apply([0, 0, 1.0])
    start = pos + rot.apply([offset[0], offset[1], 0.0]) + n * (PRESSER_RADIUS + 3e-4)
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=PRESSER_RADIUS, physicsClientId=client)
    ball = p.createMultiBody(PRESSER_MASS, shape, -1, start.tolist(), physicsClientId=client)
    cid = p.createConstraint(ball, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), start.tolist(),
                             physicsClientId=client)
    # Target 2 cm inside the finger: the constraint saturates and pushes with ~force_n.
    p.changeConstraint(cid, (start - 0.02 * n).tolist(), maxForce=force_n, physicsClientId=client)
    for _ in range(steps):
        p.stepSimulation(physicsClientId=client)
    maps = hand_pressure(client, hand)
    reaction = np.array(p.getConstraintState(cid, physicsClientId=client)[:3])
    weight = PRESSER_MASS * np.array([0, 0, -world.GRAVITY_M_S2])
    pad_pos, pad_quat = hand.pad_frame(finger)
    pad_rot = Rotation.from_quat(pad_quat)
    contact = float(-(reaction + weight) @ pad_rot.apply([0, 0, 1.0]))  # the pad's push on the sphere
    centre = pad_rot.inv().apply(np.array(p.getBasePositionAndOrientation(ball, physicsClientId=client)[0]) - pad_pos)
    p.removeConstraint(cid, physicsClientId=client)
    p.removeBody(ball, physicsClientId=client)
    return maps, contact, centre


@pytest.fixture(scope="module")
def scene():
    c = world.connect()
    hand = HumanHand(c, base_pos=(0, 0, 0.4), base_quat=Rotation.from_euler("x", 40, degrees=True).as_quat())
    for _ in range(100):
        p.stepSimulation(physicsClientId=c)
    yield c, hand
    world.disconnect(c)


def centroid(m: np.ndarray) -> np.ndarray:
    return (m[..., None] * DEFAULT_GEOMETRY.taxel_xy).sum(axis=(0, 1)) / m.sum()


def test_pad_geometry_is_the_longlin_96():
    g = PadGeometry()
    assert (g.rows, g.cols) == (8, 16) and g.taxel_centres.shape == (8, 16, 3)
    assert g.area_mm2 == pytest.approx(PAD_AREA_MM2, rel=0.01)
    assert np.allclose(g.taxel_xy.mean(axis=(0, 1)), 0.0)
    assert g.taxel_xy[0, -1, 0] > g.taxel_xy[0, 0, 0]  # columns run towards the fingertip
    with pytest.raises(ConfigError):
        PadGeometry(ray_stride=3)


@pytest.mark.parametrize("finger", FINGERS)
def test_firm_press_loads_that_fingertip_only_with_the_contact_force(scene, finger):
    client, hand = scene
    maps, contact, centre = press(client, hand, finger, force_n=8.0)
    i = FINGERS.index(finger)
    assert contact > 5.0  # a firm press actually happened
    assert maps[i].sum() == pytest.approx(contact, rel=0.10)
    assert np.all(np.delete(maps, i, axis=0) == 0.0)
    assert np.all(maps >= 0.0)
    # Physically plausible: spread over a contact patch, centred under the sphere.
    assert 6 <= np.count_nonzero(maps[i]) < 128 and maps[i].max() < 0.5 * maps[i].sum()
    assert np.linalg.norm(centroid(maps[i]) - centre[:2]) < 1.5e-3


def test_map_follows_the_contact_location(scene):
    client, hand = scene
    for offset in [(-0.005, 0.002), (0.005, -0.002)]:
        maps, contact, centre = press(client, hand, "index", force_n=4.0, offset=offset)
        assert maps[1].sum() == pytest.approx(contact, rel=0.10)
        assert np.linalg.norm(centroid(maps[1]) - centre[:2]) < 1.5e-3
        assert np.linalg.norm(centroid(maps[1]) - offset) < 2.0e-3


def test_hand_pads_match_hand_pressure_while_sliding(scene):
    client, hand = scene
    pos, quat = hand.pad_frame("middle")
    rot = Rotation.from_quat(quat)
    n = rot.apply([0, 0, 1.0])
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=PRESSER_RADIUS, physicsClientId=client)
    ball = p.createMultiBody(PRESSER_MASS, shape, -1, (pos + n * PRESSER_RADIUS).tolist(), physicsClientId=client)
    cid = p.createConstraint(ball, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), (pos + n * PRESSER_RADIUS).tolist(),
                             physicsClientId=client)
    every_step, cached = HandPads(client, hand, refresh_every=1), HandPads(client, hand, refresh_every=4)
    try:
        for k in range(400):  # press, then slide 6 mm along the pad at 3 cm/s
            slide = rot.apply([min(max(k - 200, 0), 200) * 3e-5, 0, 0])
            p.changeConstraint(cid, (pos + slide - 0.02 * n).tolist(), maxForce=3.0, physicsClientId=client)
            p.stepSimulation(physicsClientId=client)
            exact, a, b = hand_pressure(client, hand), every_step.pressure(), cached.pressure()
            assert np.array_equal(a, exact)
            assert np.allclose(b.sum(axis=(1, 2)), exact.sum(axis=(1, 2)), rtol=1e-9, atol=1e-12)
            if exact[2].sum() > 1.0:
                assert np.linalg.norm(centroid(b[2]) - centroid(exact[2])) < 0.5e-3
        assert exact[2].sum() > 2.0
    finally:
        p.removeConstraint(cid, physicsClientId=client)
        p.removeBody(ball, physicsClientId=client)
    with pytest.raises(ConfigError):
        HandPads(client, hand, refresh_every=0)


def test_same_press_gives_identical_maps():
    def once() -> np.ndarray:
        c = world.connect()
        try:
            hand = HumanHand(c, base_pos=(0, 0, 0.4))
            return press(c, hand, "ring", force_n=5.0, steps=300)[0]
        finally:
            world.disconnect(c)

    a, b = once(), once()
    assert a.sum() > 1.0 and np.array_equal(a, b)


def test_no_contact_gives_zero_true_force(scene):
    client, hand = scene
    assert np.all(hand_pressure(client, hand) == 0.0)
    assert np.all(pad_pressure(client, hand, hand.pad_link["middle"]) == 0.0)


def test_pad_without_compliance_is_refused(scene):
    client, _ = scene
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.01] * 3, physicsClientId=client)
    rigid = p.createMultiBody(0.1, shape, -1, [1.0, 1.0, 1.0], physicsClientId=client)
    try:
        with pytest.raises(ConfigError, match="no contact stiffness"):
            pad_pressure(client, rigid, -1)
    finally:
        p.removeBody(rigid, physicsClientId=client)


# --------------------------------------------------------------------------- sensor model
def run_frames(model: TactileSensorModel, force, seconds: float, t0_ns: int = 0):
    """Feed a constant (or callable t_s -> map) true force at 1 kHz; return the frames."""
    frames = []
    for k in range(int(round(seconds * 1000))):
        t_ns = t0_ns + k * 1_000_000
        f = force(k / 1000.0) if callable(force) else force
        out = model.step(f, t_ns)
        if out is not None:
            frames.append(out)
    return frames


ZERO = np.zeros(TACTILE_SHAPE)


def test_frames_are_60hz_means_of_1khz_samples():
    model = TactileSensorModel(TactileSensorConfig(), np.random.default_rng(0))
    frames = run_frames(model, ZERO, 1.0)
    assert len(frames) == 60
    assert sum(f.n_samples for f in frames) == 1000
    assert {f.n_samples for f in frames} <= {16, 17}
    assert [f.seq for f in frames] == list(range(60))
    raw, force, n_samples, seq, device_ns = frames[-1]
    assert raw.dtype == np.uint16 and raw.shape == TACTILE_SHAPE
    assert force.dtype == np.float32 and force.shape == TACTILE_SHAPE
    assert device_ns == 999_000_000


def test_no_contact_frames_show_only_bias_and_noise():
    cfg = TactileSensorConfig.no_faults()
    model = TactileSensorModel(cfg, np.random.default_rng(1))
    frames = run_frames(model, ZERO, 2.0)
    raw = np.stack([f.raw for f in frames]).astype(float)
    dev = raw - model.bias_counts
    # Bias per taxel (not zero: the pads have offsets), noise averaged over ~16 samples.
    assert np.abs(raw.mean(axis=0) - model.bias_counts).max() < 1.0
    assert dev.std() == pytest.approx(cfg.noise_std_counts / np.sqrt(16.7), rel=0.35)
    assert np.abs(dev).max() < 3.5  # nothing touch-like: no ghost in the no-fault config
    assert model.ghost_onsets == 0


def test_ghost_touches_appear_at_the_configured_rate():
    rate, seconds = 1.0, 40.0
    cfg = TactileSensorConfig.no_faults(ghost_rate_hz=rate, ghost_force_n=(1.0, 2.0), ghost_duration_s=0.1)
    model = TactileSensorModel(cfg, np.random.default_rng(2))
    frames = run_frames(model, ZERO, seconds)
    excess_n = (np.stack([f.raw for f in frames]) - model.bias_counts).sum(axis=(2, 3)) * NEWTONS_PER_COUNT
    touched = excess_n > 0.3  # (frames, 5): a blob of >= 0.3 N on a pad with no contact
    onsets = int((touched[1:] & ~touched[:-1]).sum() + touched[0].sum())
    expected = rate * seconds * len(FINGERS)
    assert abs(model.ghost_onsets - expected) < 4 * np.sqrt(expected)
    assert 0.8 * model.ghost_onsets <= onsets <= model.ghost_onsets  # overlapping ghosts merge


def test_saturation_at_20n_per_pad_and_adc_full_scale():
    model = TactileSensorModel(TactileSensorConfig.ideal(), np.random.default_rng(0))
    f = np.zeros(TACTILE_SHAPE)
    f[0] = 40.0 / 128  # 40 N spread over the thumb pad
    f[1, 3, 7] = 30.0  # 30 N on one index taxel
    f[2, 4, 4] = 5.0  # in range
    frames = run_frames(model, f, 0.1)
    raw, force = frames[-1].raw, frames[-1].force
    assert force[0].sum() == pytest.approx(20.0, abs=0.35)
    assert raw[1, 3, 7] == ADC_MAX and raw.max() <= ADC_MAX
    assert force[2].sum() == pytest.approx(5.0, abs=NEWTONS_PER_COUNT)


def test_adc_quantisation():
    model = TactileSensorModel(TactileSensorConfig.ideal(), np.random.default_rng(0))
    f = np.random.default_rng(5).uniform(0, 0.1, TACTILE_SHAPE)
    frames = run_frames(model, f, 0.05)
    raw, force = frames[-1].raw, frames[-1].force
    assert np.array_equal(raw, np.rint(f / NEWTONS_PER_COUNT).astype(np.uint16))
    assert np.array_equal(force, (raw * NEWTONS_PER_COUNT).astype(np.float32))
    steps = force.astype(np.float64) / NEWTONS_PER_COUNT
    assert np.allclose(steps, np.rint(steps), atol=1e-3)  # force comes in whole counts


def test_hysteresis_unloading_reads_higher_than_loading():
    model = TactileSensorModel(TactileSensorConfig.ideal(hysteresis=0.05), np.random.default_rng(0))
    f = np.zeros(TACTILE_SHAPE)

    def ramp(t_s: float) -> np.ndarray:  # 0 -> 10 N -> 0 over 2 s on the middle pad
        f[2, 4, 8] = 10.0 * (1 - abs(t_s - 1.0))
        return f

    frames = run_frames(model, ramp, 2.0)
    reading = np.array([fr.force[2].sum() for fr in frames])
    t = (np.array([fr.device_ns for fr in frames]) * 1e-9)
    load = np.interp(0.5, t[t < 1], reading[t < 1])
    unload = np.interp(1.5, t[t > 1], reading[t > 1])
    assert unload > load + 0.1


def test_thermal_warmup_raises_the_offset():
    cfg = TactileSensorConfig.no_faults(warmup_counts=20.0, warmup_tau_s=10.0)
    model = TactileSensorModel(cfg, np.random.default_rng(0))
    cold = np.stack([fr.raw for fr in run_frames(model, ZERO, 0.5)]).mean()
    warm = np.stack([fr.raw for fr in run_frames(model, ZERO, 0.5, t0_ns=100_000_000_000)]).mean()
    assert warm - cold == pytest.approx(20.0, rel=0.15)


def test_same_seed_gives_identical_frames():
    rng_f = np.random.default_rng(9)
    forces = rng_f.uniform(0, 0.2, (200,) + TACTILE_SHAPE)
    cfg = TactileSensorConfig(ghost_rate_hz=5.0)  # every fault on

    def frames(seed: int):
        model = TactileSensorModel(cfg, np.random.default_rng(seed))
        return run_frames(model, lambda t: forces[int(round(t * 1000))], 0.2)

    a, b, c = frames(4), frames(4), frames(5)
    assert all(np.array_equal(x.raw, y.raw) and np.array_equal(x.force, y.force) for x, y in zip(a, b))
    assert not all(np.array_equal(x.raw, y.raw) for x, y in zip(a, c))


def test_sensor_config_is_validated():
    with pytest.raises(ConfigError):
        TactileSensorConfig(noise_std_counts=-1.0)
    with pytest.raises(ConfigError):
        TactileSensorConfig(ghost_force_n=(2.0, 1.0))
    with pytest.raises(ConfigError):
        TactileSensorModel(TactileSensorConfig(), 0)  # randomness comes from a seeded Generator
    model = TactileSensorModel(TactileSensorConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError):
        model.sample(np.zeros((5, 8, 15)), 0)
    with pytest.raises(ValueError):
        model.frame()
