"""Contact-aware retargeting (retarget/contact.py) and the prompted glove calibration."""
from __future__ import annotations

import numpy as np
import pytest

from dexvitac_lib.bodies.glove import GloveCalibration, fit_calibration, prompted_poses
from dexvitac_lib.bodies.handmodel import HandKinematics
from dexvitac_lib.bodies.human_hand import JOINT_LIMITS_RAD
from dexvitac_lib.bodies.robots import get_robot
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.retarget.contact import (ContactConfig, ContactRetargeter, alignment_errors, contact_weights,
                                           pinch_members)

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


def test_contact_weights_ramp_in_before_and_out_after_a_contact():
    t = np.arange(0, 3, 1 / 60)
    f = np.zeros((len(t), 5))
    f[(t >= 1.0) & (t < 2.0), 1] = 1.0
    cfg = ContactConfig(lead_s=0.4, lag_s=0.2)
    w = contact_weights(f, t, cfg)
    at = lambda s: w[np.argmin(np.abs(t - s)), 1]  # noqa: E731
    assert at(0.5) == 0 and at(1.5) == 1 and at(2.5) == 0
    assert at(0.8) == pytest.approx(0.5, abs=0.05)  # halfway through the lead
    assert 0 < at(2.05) < 1
    assert (w[:, [0, 2, 3, 4]] == 0).all()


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
    res = cr.retarget(free, contact, normals, w)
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
    res = ContactRetargeter(SPEC).retarget(free, contact, nrm, w)
    err = alignment_errors(KIN, res.actuators, res.offset_m, contact, nrm, w >= 1, THUMB)
    assert err["pad_mm"].max() < 2.0 and err["normal_deg"].max() < 3.0
    assert err["aperture_mm"].size == 0  # no thumb: not a pinch


def test_frames_without_contact_keep_the_plain_solution_and_no_offset():
    n = 5
    free = np.repeat(KIN.pads_and_jacobians(0.5 * (KIN.lower + KIN.upper))[0][None], n, 0)
    plain = np.repeat((0.4 * KIN.upper)[None], n, 0)
    res = ContactRetargeter(SPEC).retarget(free, free, np.ones_like(free) / np.sqrt(3), np.zeros((n, 5)), plain)
    assert np.array_equal(res.actuators, plain) and not res.offset_m.any()


def test_bad_shapes_are_refused():
    with pytest.raises(ConfigError):
        ContactRetargeter(SPEC).retarget(np.zeros((3, 4, 3)), np.zeros((3, 4, 3)), np.zeros((3, 4, 3)), np.zeros((3, 4)))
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
