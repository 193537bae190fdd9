"""An Inspire RH56DFTP-class hand, generated from its published kinematic facts.

Published facts used (DESIGN.md, "Robots"): 6 actuators, 12 joints; thumb yaw
[0, 1.308] rad; thumb pitch [0, 0.6] rad with thumb intermediate = 1.334 x pitch and
thumb distal = 0.667 x pitch; each finger proximal [0, 1.47] rad with its intermediate
= 1.06399 x proximal - 0.04545 rad (the distal phalanx is fused to the intermediate).

Link lengths are not published with those facts. The RH56 is an approximately 1:1 copy
of an adult human hand (540 g), so the segments are rounded adult phalanx length means
(Buryanov & Kotiuk, "Proportions of hand segments", Int. J. Morphol. 28(3), 2010:
proximal / middle / distal phalanges, index ~40/22/16 mm, middle ~45/26/17, ring
~41/26/17, little ~33/18/16, thumb metacarpal/proximal/distal ~46/31/24 mm); the
robot's intermediate link spans middle + distal phalanx. Knuckle spacing ~19 mm, palm
80 x 30 mm, wrist flange to middle fingertip 185 mm (an adult hand length is ~180-190 mm).

Command channels of the real hand: little, ring, middle, index, thumb bend, thumb
rotation, each 0..1000. Convention used here (the vendor's): 1000 = open, i.e. the
joint at its lower limit (finger straight, thumb not rotated), 0 = closed (upper
limit), linear in between. :func:`to_command` / :func:`from_command` convert.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.handmodel import HandSpec, JointSpec, LinkSpec, Shape, frame, pad_joint, segment

THUMB_YAW_MAX = 1.308
THUMB_PITCH_MAX = 0.6
THUMB_INTER_RATIO = 1.334
THUMB_DISTAL_RATIO = 0.667
FINGER_PROX_MAX = 1.47
FINGER_INTER_RATIO = 1.06399
FINGER_INTER_OFFSET = -0.04545

# finger: (knuckle y, knuckle z, proximal length, intermediate length, width), metres.
_FINGERS = {
    "index": (0.028, 0.093, 0.040, 0.038, 0.016),
    "middle": (0.009, 0.097, 0.045, 0.043, 0.016),
    "ring": (-0.010, 0.094, 0.041, 0.042, 0.015),
    "little": (-0.029, 0.086, 0.033, 0.034, 0.014),
}
_THICK = 0.014  # finger segment thickness (palm normal), m
_THUMB_BASE = (-0.005, 0.024, 0.035)  # thumb rotation axis origin on the palm, m
# Thumb direction at yaw 0: 30 deg from the distal axis towards radial. Base and rest angle
# were picked on a coarse grid so that the thumb pad can meet the index, middle and ring pads
# (pinch), as the real hand does; they are not published values.
_THUMB_REST_DEG = 30.0
_THUMB_LEN = (0.046, 0.031, 0.026)  # proximal (metacarpal-like), intermediate, distal, m
# Actuator torques (N m) from the RH56 datasheet forces (fingertip ~10 N, thumb grip 15 N)
# times the lever to the fingertip (~0.075 m): so simulated pinch forces stay realistic.
_FINGER_TORQUE, _THUMB_PITCH_TORQUE, _THUMB_YAW_TORQUE = 0.75, 1.2, 0.8

#: Actuators in spec order (the F_R output order).
ACTUATORS = ("thumb_yaw", "thumb_pitch", "index_proximal", "middle_proximal", "ring_proximal",
             "little_proximal")
#: The real hand's command channel order, each mapped to an actuator.
COMMAND_CHANNELS = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rotation")
_CHANNEL_ACTUATOR = ("little_proximal", "ring_proximal", "middle_proximal", "index_proximal",
                     "thumb_pitch", "thumb_yaw")
COMMAND_MAX = 1000


def build_inspire_spec(name: str = "inspire_rh56_right") -> HandSpec:
    """The RH56DFTP-class right hand: 6 actuators, 12 revolute joints, 5 pads."""
    links = [LinkSpec("hand_base", 0.30, (Shape("box", (0.030, 0.080, 0.088), (0.0, 0.0, 0.044)),))]
    joints: list[JointSpec] = []
    for f, (y, z, lp, li, w) in _FINGERS.items():
        links += [segment(f"{f}_proximal_link", lp, w, _THICK, 0.012),
                  segment(f"{f}_intermediate_link", li, w * 0.95, _THICK * 0.95, 0.010)]
        joints += [
            JointSpec(f"{f}_proximal", "hand_base", f"{f}_proximal_link", (0.0, y, z),
                      lower=0.0, upper=FINGER_PROX_MAX, effort=_FINGER_TORQUE),
            JointSpec(f"{f}_intermediate", f"{f}_proximal_link", f"{f}_intermediate_link", (0.0, 0.0, lp),
                      lower=FINGER_INTER_OFFSET, upper=FINGER_INTER_RATIO * FINGER_PROX_MAX + FINGER_INTER_OFFSET,
                      effort=2.0, mimic=(f"{f}_proximal", FINGER_INTER_RATIO, FINGER_INTER_OFFSET)),
        ]
        pl, pj = pad_joint(f, f"{f}_intermediate_link", li, _THICK * 0.95)
        links.append(pl)
        joints.append(pj)
    # Thumb: yaw about -z (the palm's long axis) swings the thumb from beside the palm to
    # in front of it; its flexion axis (+y of the thumb frame) then curls it across the palm.
    rest = np.radians(_THUMB_REST_DEG)
    d0 = np.array([0.0, np.sin(rest), np.cos(rest)])
    l1, l2, l3 = _THUMB_LEN
    links += [LinkSpec("thumb_yaw_link", 0.015, (Shape("cylinder", (0.009, 0.016)),)),
              segment("thumb_proximal_link", l1, 0.018, 0.016, 0.020),
              segment("thumb_intermediate_link", l2, 0.017, 0.015, 0.010),
              segment("thumb_distal_link", l3, 0.016, 0.014, 0.008)]
    joints += [
        JointSpec("thumb_yaw", "hand_base", "thumb_yaw_link", _THUMB_BASE, axis=(0.0, 0.0, -1.0),
                  lower=0.0, upper=THUMB_YAW_MAX, effort=_THUMB_YAW_TORQUE),
        JointSpec("thumb_pitch", "thumb_yaw_link", "thumb_proximal_link", tuple(0.010 * d0),
                  frame(d0, (1.0, 0.0, 0.0)), lower=0.0, upper=THUMB_PITCH_MAX, effort=_THUMB_PITCH_TORQUE),
        JointSpec("thumb_intermediate", "thumb_proximal_link", "thumb_intermediate_link", (0.0, 0.0, l1),
                  lower=0.0, upper=THUMB_INTER_RATIO * THUMB_PITCH_MAX, effort=2.0,
                  mimic=("thumb_pitch", THUMB_INTER_RATIO, 0.0)),
        JointSpec("thumb_distal", "thumb_intermediate_link", "thumb_distal_link", (0.0, 0.0, l2),
                  lower=0.0, upper=THUMB_DISTAL_RATIO * THUMB_PITCH_MAX, effort=2.0,
                  mimic=("thumb_pitch", THUMB_DISTAL_RATIO, 0.0)),
    ]
    pl, pj = pad_joint("thumb", "thumb_distal_link", l3, 0.014)
    links.append(pl)
    joints.append(pj)
    _, mz, mp, mi, _ = _FINGERS["middle"]
    return HandSpec(name, "hand_base", tuple(links), tuple(joints), ACTUATORS,
                    ("thumb", "index", "middle", "ring", "little"), hand_length_m=mz + mp + mi)


_PERM = np.array([ACTUATORS.index(a) for a in _CHANNEL_ACTUATOR])  # channel k -> actuator _PERM[k]


@lru_cache(maxsize=1)
def _channel_limits() -> tuple[np.ndarray, np.ndarray]:
    lo, hi = build_inspire_spec().actuator_limits()
    return lo[_PERM], hi[_PERM]


def to_command(a: np.ndarray) -> np.ndarray:
    """Actuator angles ``(..., 6)`` rad (ACTUATORS order) -> commands ``(..., 6)`` int in
    0..1000 (COMMAND_CHANNELS order; 1000 = open / lower limit). Out-of-range angles saturate."""
    lo, hi = _channel_limits()
    frac = (np.asarray(a, float)[..., _PERM] - lo) / (hi - lo)
    return np.rint(COMMAND_MAX * (1.0 - np.clip(frac, 0.0, 1.0))).astype(np.int32)


def from_command(cmd: np.ndarray) -> np.ndarray:
    """Commands ``(..., 6)`` in 0..1000 (COMMAND_CHANNELS order) -> actuator angles
    ``(..., 6)`` rad (ACTUATORS order). Raises ConfigError for values outside 0..1000."""
    cmd = np.asarray(cmd, float)
    if cmd.shape[-1:] != (6,) or np.any((cmd < 0) | (cmd > COMMAND_MAX)) or not np.all(np.isfinite(cmd)):
        raise ConfigError(f"Inspire commands must be (..., 6) finite values in 0..{COMMAND_MAX}, "
                          f"got shape {cmd.shape}")
    lo, hi = _channel_limits()
    out = np.empty_like(cmd)
    out[..., _PERM] = lo + (1.0 - cmd / COMMAND_MAX) * (hi - lo)
    return out
