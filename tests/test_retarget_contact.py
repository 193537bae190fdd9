"""Contact-aware retargeting (retarget/contact.py) and the prompted glove calibration."""
from __future__ import annotations

import numpy as np
import pytest

from dexvitac_lib.bodies.glove import GloveCalibration, fit_calibration, prompted_poses
from dexvitac_lib.bodies.handmodel import HandKinematics
from dexvitac_lib.bodies.human_hand import JOINT_LIMITS_RAD
from dexvitac_lib.bodies.robots import get_robot
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.retarget.contact import (ContactConfig, ContactRetargeter, alignment_errors, contact_schedule,
                                           contact_weights, pinch_members)

SPEC = get_robot("inspire_xarm6").hand()
KIN = HandKinematics(SPEC)
THUMB, INDEX = SPEC.fingers.index("thumb"), SPEC.fingers.index("index")


def test_pad_normal_jacobian_matches_finite_differences():
    a = 0.3 * KIN.lower + 0.7 * KIN.upper
    tips, normals, Jt, Jn = KIN.pads_and_jacobians(a)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1)
    for i in range(len(a)):
        b = a.copy()
        b[i] += 1e-6
        t2, n2 = KIN.pads_and_jacobians(b)[:2]
        assert np.allclose((t2 - tips).ravel() / 1e-6, Jt[:, i], atol=1e-4)
        assert np.allclose((n2 - normals).ravel() / 1e-6, Jn[:, i], atol=1e-4)


def test_contact_schedule_pre_shapes_over_the_approach_and_blends_out_after():
    t = np.arange(0, 4, 1 / 60)
    f = np.zeros((len(t), 5))
    f[(t >= 2.0) & (t < 3.0), 1] = 1.0
    cfg = ContactConfig(approach_s=1.2, blend_s=0.3, close_s=0.35, open_margin_m=0.01)
    s = contact_schedule(f, t, cfg)
    at = lambda x, sec: x[np.argmin(np.abs(t - sec)), 1]  # noqa: E731
    onset = int(np.argmin(np.abs(t - 2.0)))
    assert at(s.weight, 0.7) == 0 and at(s.weight, 2.5) == 1 and at(s.weight, 3.4) == 0
    assert at(s.weight, 0.95) == pytest.approx(0.5, abs=0.05)  # halfway through the blend-in (0.8-1.1 s)
    assert at(s.weight, 1.2) == 1 and 0 < at(s.weight, 3.15) < 1
    # the approach targets the contact's first frame, held open by the margin until close_s before it
    assert at(s.source, 1.2) == onset and at(s.source, 2.5) == int(np.argmin(np.abs(t - 2.5)))
    assert at(s.open_m, 1.2) == pytest.approx(0.01) and at(s.open_m, 1.6) == pytest.approx(0.01)
    assert 0 < at(s.open_m, 1.85) < 0.01 and at(s.open_m, 2.5) == 0 and at(s.open_m, 3.1) == 0
    assert (np.abs(np.diff(s.weight[:, 1])) < 0.1).all()  # no jump in the weight
    assert (s.weight[:, [0, 2, 3, 4]] == 0).all() and np.array_equal(contact_weights(f, t, cfg), s.weight)
    # a second contact 0.5 s after the first (a stroke): aligned throughout, no margin
    f2 = f.copy()
    f2[(t >= 3.5) & (t < 3.8), 1] = 1.0
    s2 = contact_schedule(f2, t, cfg)
    gap = (t >= 3.0) & (t < 3.5)
    assert (s2.open_m[gap, 1] == 0).all() and (s2.weight[gap, 1] == 1).all()
    assert np.array_equal(s2.open_m[t < 3.0], s.open_m[t < 3.0])
    with pytest.raises(ConfigError):
        ContactConfig(approach_s=0.5, blend_s=0.3, close_s=0.35)  # would close before aligning
    with pytest.raises(ConfigError, match="close_s > 0"):
        ContactConfig(close_s=0.0, open_margin_m=0.01)  # a margin that would never close
    blend_only = ContactConfig(approach_s=0.3, blend_s=0.3, close_s=0.0, open_margin_m=0.0)
    b = contact_schedule(f, t, blend_only)  # no pre-shape margin; the blend starts 0.3 s before the 2.0 s onset
    ramp = (t > 1.72) & (t < 2.0)
    assert (b.open_m == 0).all() and (b.weight[t < 1.7, 1] == 0).all() and (0 < b.weight[ramp, 1]).all()


def _pinch_frames(a_star: np.ndarray, shift_m: np.ndarray, n: int = 40):
    """A synthetic pinch the robot can make: the robot's own pads at ``a_star`` moved by
    ``shift_m`` as the human's contacts, their normals facing each other along the line
    between them, the weight ramping in over the first half."""
    tips, _ = KIN.pads_and_jacobians(a_star)[:2]
    contact = tips + shift_m
    u = (contact[INDEX] - contact[THUMB]) / np.linalg.norm(contact[INDEX] - contact[THUMB])
    normals = np.tile([1.0, 0.0, 0.0], (5, 1))
    normals[THUMB], normals[INDEX] = u, -u
    free = KIN.pads_and_jacobians(0.5 * (KIN.lower + KIN.upper))[0]
    w = np.zeros((n, 5))
    w[:, [THUMB, INDEX]] = np.minimum(np.arange(n) / (n / 2), 1)[:, None]
    rep = lambda x: np.repeat(x[None], n, 0)  # noqa: E731
    return rep(free), rep(contact), rep(normals), w


def test_a_pinch_is_aligned_in_its_own_frame_within_2_mm_and_the_pads_face_the_contact():
    a_star = np.array([1.1, 0.0, 0.45, 0.45, 0.45, 0.45])  # a thumb-index pinch, ~20 mm aperture
    shift = np.array([0.012, -0.006, 0.010])  # the object is 17 mm off where this pinch sits
    free, contact, normals, w = _pinch_frames(a_star, shift)
    cr = ContactRetargeter(SPEC, ContactConfig(squeeze_m=0.0))
    res = cr.retarget(free, contact, normals, w, t_s=np.arange(len(w)) / 60)
    touching = w >= 1
    after = alignment_errors(KIN, res.actuators, res.offset_m, contact, normals, touching, THUMB)
    t_star, n_star = KIN.pads_and_jacobians(a_star)[:2]
    v = (t_star[INDEX] - t_star[THUMB]) / np.linalg.norm(t_star[INDEX] - t_star[THUMB])
    best_facing = np.degrees(np.arccos([n_star[THUMB] @ v, -(n_star[INDEX] @ v)])).mean()
    assert after["aperture_mm"].max() < 2.0
    assert after["centroid_mm"].max() < 2.0
    assert after["facing_deg"].max() < best_facing + 5.0
    # plain F_R has no wrist offset: the same hand pose leaves the pinch where the hand is
    plain = alignment_errors(KIN, np.repeat(a_star[None], len(w), 0), np.zeros((len(w), 3)), contact, normals,
                             touching, THUMB)
    assert plain["centroid_mm"].min() > 1e3 * np.linalg.norm(shift) - 1.0
    assert pinch_members(normals[-1], w[-1], THUMB) == [INDEX]


def test_a_press_puts_the_pad_on_the_contact_with_its_normal():
    a_star = np.array([0.3, 0.2, 0.6, 0.3, 0.3, 0.3])
    tips, normals = KIN.pads_and_jacobians(a_star)[:2]
    shift = np.array([0.0, 0.004, -0.006])
    n = 40
    w = np.zeros((n, 5))
    w[:, INDEX] = np.minimum(np.arange(n) / 20, 1)
    free = np.repeat(KIN.pads_and_jacobians(0.5 * (KIN.lower + KIN.upper))[0][None], n, 0)
    contact, nrm = np.repeat((tips + shift)[None], n, 0), np.repeat(normals[None], n, 0)
    res = ContactRetargeter(SPEC).retarget(free, contact, nrm, w, t_s=np.arange(n) / 60)
    err = alignment_errors(KIN, res.actuators, res.offset_m, contact, nrm, w >= 1, THUMB)
    assert err["pad_mm"].max() < 2.0 and err["normal_deg"].max() < 3.0
    assert err["aperture_mm"].size == 0  # no thumb: not a pinch


def test_frames_without_contact_keep_the_plain_solution_and_no_offset():
    n = 5
    free = np.repeat(KIN.pads_and_jacobians(0.5 * (KIN.lower + KIN.upper))[0][None], n, 0)
    plain = np.repeat((0.4 * KIN.upper)[None], n, 0)
    res = ContactRetargeter(SPEC).retarget(free, free, np.ones_like(free) / np.sqrt(3), np.zeros((n, 5)), plain,
                                          t_s=np.arange(n) / 60)
    assert np.array_equal(res.actuators, plain) and not res.offset_m.any()


def _approach_and_pinch(shift_m: np.ndarray, cfg: ContactConfig):
    """4 s at 60 Hz: a thumb-index pinch the robot can make (its pads at ``A_PINCH``), moved
    by ``shift_m``, held from 2.0 to 3.0 s; before it the human's pads are 15 mm wider (the
    approach). Plain F_R sits at mid-range. Returns the retargeting inputs and the schedule."""
    t = np.arange(0, 4, 1 / 60)
    n = len(t)
    tips = KIN.pads_and_jacobians(A_PINCH)[0] + shift_m
    u = (tips[INDEX] - tips[THUMB]) / np.linalg.norm(tips[INDEX] - tips[THUMB])
    normals = np.tile([1.0, 0.0, 0.0], (5, 1))
    normals[THUMB], normals[INDEX] = u, -u
    contact = np.repeat(tips[None], n, 0)
    on = (t >= 2.0) & (t < 3.0)
    contact[~on, INDEX] += 0.015 * u  # the human's hand is open before and after the pinch
    force = np.zeros((n, 5))
    force[np.ix_(on, [THUMB, INDEX])] = 1.0
    mid = 0.5 * (KIN.lower + KIN.upper)
    free = np.repeat(KIN.pads_and_jacobians(mid)[0][None], n, 0)
    return t, free, contact, np.repeat(normals[None], n, 0), force, np.repeat(mid[None], n, 0), contact_schedule(force, t, cfg)


A_PINCH = np.array([1.1, 0.0, 0.45, 0.45, 0.45, 0.45])  # a thumb-index pinch, ~20 mm aperture


def test_the_alignment_blends_in_and_out_within_its_rate_limits():
    # the pinch is 40 mm from where the robot's sits: the wrist offset must carry it there
    cfg = ContactConfig(squeeze_m=0.0)
    t, free, contact, normals, force, plain, s = _approach_and_pinch(np.array([0.03, -0.02, 0.02]), cfg)
    cr = ContactRetargeter(SPEC, cfg)
    cr.reset(plain[0])
    res = cr.retarget(free, s.gather(contact), s.gather(normals), s.weight, plain, t_s=t, open_m=s.open_m)
    dt = 1 / 60
    step_d = np.linalg.norm(np.diff(res.offset_m, axis=0), axis=1)
    step_a = np.abs(np.diff(res.actuators - plain, axis=0))
    # the old alignment moved the wrist by the whole offset (~40 mm) and the actuators by tens of
    # degrees in one frame at the end of the ramp; it now moves by at most its range per blend
    assert step_d.max() <= cr.offset_speed_m_s * dt * (1 + 1e-9)
    assert step_d.max() <= 1e-3 * 3.4  # 0.2 m/s at 60 Hz
    assert (step_a <= cr.actuator_speed_rad_s * dt * (1 + 1e-9)).all()
    # ... and is still in place: aligned before the contact and on it, and gone after the release
    on = force[:, THUMB] > 0
    err = alignment_errors(KIN, res.actuators, res.offset_m, contact, normals, force > 0, THUMB)
    assert err["centroid_mm"].max() < 2.0 and err["aperture_mm"].max() < 2.0
    assert 1e3 * np.linalg.norm(res.offset_m[on], axis=1).min() > 30.0
    assert np.array_equal(res.actuators[:30], plain[:30]) and not res.offset_m[:30].any()  # before the approach
    assert np.allclose(res.actuators[-10:], plain[-10:]) and np.allclose(res.offset_m[-10:], 0)  # released


def test_the_approach_pre_shapes_the_contact_open_by_the_margin_then_closes():
    cfg = ContactConfig(squeeze_m=0.0, open_margin_m=0.01)
    t, free, contact, normals, force, plain, s = _approach_and_pinch(np.array([0.01, -0.005, 0.008]), cfg)
    cr = ContactRetargeter(SPEC, cfg)
    cr.reset(plain[0])
    res = cr.retarget(free, s.gather(contact), s.gather(normals), s.weight, plain, t_s=t, open_m=s.open_m)
    tips = np.array([KIN.pads_and_jacobians(a)[0] for a in res.actuators]) + res.offset_m[:, None]
    human = contact[np.argmax(force[:, THUMB] > 0)]  # the human's pads at the pinch's first frame
    gap = lambda p: np.linalg.norm(p[INDEX] - p[THUMB])  # noqa: E731
    centroid = lambda p: 0.5 * (p[INDEX] + p[THUMB])  # noqa: E731
    for sec in (1.3, 1.6):  # aligned, still open (the human's hand is 15 mm wider here: not followed)
        k = int(np.argmin(np.abs(t - sec)))
        assert 1e3 * (gap(tips[k]) - gap(human)) == pytest.approx(20.0, abs=2.0)
        # mm; the vendor thumb chain reaches this held-open pinch's centroid to 2.2 mm (the old thumb 1-2 mm)
        assert 1e3 * np.linalg.norm(centroid(tips[k]) - centroid(human)) < 3.0
    k = int(np.argmin(np.abs(t - 2.0)))  # closed onto the contact at its first frame
    assert abs(1e3 * (gap(tips[k]) - gap(human))) < 2.0
    gaps = np.array([gap(p) for p in tips[(t > 1.3) & (t < 2.0)]])
    assert (np.diff(gaps) <= 1e-4).all()  # closing, never re-opening


def test_a_held_frame_at_the_onset_keeps_its_approach():
    """A held glove frame at a contact's first frame holds that frame only: the approach
    frames aimed at it keep their (finite) targets."""
    t, free, contact, normals, force, plain, s = _approach_and_pinch(np.zeros(3), ContactConfig())
    onset = int(np.argmax(force[:, THUMB] > 0))
    held = np.zeros(len(t), bool)
    held[onset] = True
    approach = (s.source[:, THUMB] == onset) & (np.arange(len(t)) < onset)
    assert approach.sum() > 30  # the approach is aimed at the onset frame
    got = s.gather(contact, held)
    assert np.isnan(got[onset]).all() and np.isfinite(got[approach]).all()
    np.testing.assert_array_equal(got[approach], s.gather(contact)[approach])


def test_bad_shapes_are_refused():
    with pytest.raises(ConfigError):
        ContactRetargeter(SPEC).retarget(np.zeros((3, 4, 3)), np.zeros((3, 4, 3)), np.zeros((3, 4, 3)), np.zeros((3, 4)),
                                         t_s=np.arange(3) / 60)
    with pytest.raises(ConfigError):
        ContactConfig(free_weight=2.0)


def test_fit_calibration_recovers_an_exact_linear_glove():
    truth = GloveCalibration.for_operator("someone")
    poses = prompted_poses()
    readings = (np.degrees(poses) * np.asarray(truth.scale) + np.asarray(truth.offset_deg))[:, None, :].repeat(4, 1)
    fit = fit_calibration(readings, poses)
    assert np.allclose(fit.offset_deg, truth.offset_deg, atol=1e-6)
    assert np.allclose(fit.scale, truth.scale, atol=1e-8)


def test_prompted_calibration_beats_nominal_for_every_sample_operator():
    from dexvitac_lib.sim.sensors import prompted_calibration_recording

    rng = np.random.default_rng(0)
    q = np.degrees(rng.uniform(JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1], (500, 20)))

    def joint_rms(cal, truth):
        reading = q * np.asarray(truth.scale) + np.asarray(truth.offset_deg)
        return np.sqrt(np.mean(((reading - np.asarray(cal.offset_deg)) / np.asarray(cal.scale) - q) ** 2))

    for op in ("op1", "op2"):
        truth = GloveCalibration.for_operator(op)
        fit = fit_calibration(*prompted_calibration_recording(op))
        assert joint_rms(fit, truth) < 0.75 * joint_rms(GloveCalibration.identity(), truth)
