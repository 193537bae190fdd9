"""An Inspire RH56DFTP-class hand, generated from its published kinematic facts.

Published facts used (DESIGN.md, "Robots"): 6 actuators, 12 joints; thumb yaw
[0, 1.308] rad; thumb pitch [0, 0.6] rad with thumb intermediate = 1.334 x pitch and
thumb distal = 0.667 x pitch; each finger proximal [0, 1.47] rad with its intermediate
= 1.06399 x proximal - 0.04545 rad (the distal phalanx is fused to the intermediate).

Geometry from the vendor's URDF (dexsuite/dex-urdf,
robots/hands/inspire_hand/inspire_hand_right.urdf, read for its joint origins only; no
file or mesh is copied): the thumb's whole chain - its yaw joint's position and axis
relative to the index knuckle, the pitch (flexion) axis and its rest orientation, the
three thumb segments (56.0 / 22.7 / 24.6 mm joint to joint to tip, the rest bends between
them) - and the index finger's segment lengths (32.1 / 45 mm). So the thumb pad meets
the index pad as on the real hand: the best pad-to-pad pinch within 5 mm has the pad
normals 82 deg apart (bodies.pinch), against 66 deg for the earlier grid-picked thumb
(180 = facing: even the real hand's tip pinch is closer to perpendicular than opposed).

Still estimated (not in the URDF's joints, or not used): the palm (wrist flange to
knuckles: 137 mm from the vendor URDF's base frame, here 86-97 mm), the knuckle layout, the middle / ring / little segments (see _FINGERS),
segment widths and thicknesses. The RH56 is an approximately 1:1 copy of an adult human
hand (540 g), so those are rounded adult phalanx length means (Buryanov & Kotiuk,
"Proportions of hand segments", Int. J. Morphol. 28(3), 2010: proximal / middle / distal
phalanges, middle ~45/26/17, ring ~41/26/17, little ~33/18/16 mm); the robot's
intermediate link spans middle + distal phalanx. Knuckle spacing ~19 mm (as the vendor's),
palm 80 x 30 mm, wrist flange to middle fingertip 185 mm (an adult hand length is ~180-190 mm).

Command channels of the real hand: little, ring, middle, index, thumb bend, thumb
rotation, each 0..1000. Convention used here (the vendor's): 1000 = open, i.e. the
joint at its lower limit (finger straight, thumb not rotated), 0 = closed (upper
limit), linear in between. :func:`to_command` / :func:`from_command` convert.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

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
# Knuckle positions are this module's estimate (see the docstring). The index, the thumb's
# pinch partner, has the vendor URDF's segment lengths (dexsuite/dex-urdf,
# robots/hands/inspire_hand/inspire_hand_right.urdf): proximal = the index_intermediate_joint
# offset in the flexion plane, |(-0.0026138, 0.032026)| = 32.1 mm; intermediate = the
# index_tip point, 45 mm along the link. The vendor's middle / ring / little (32.1 mm, then
# 48 / 45 / 37 mm) are not used: with the middle's short proximal and long intermediate the
# gear coupling drifts 0.046 rad under tests/test_retarget_hand.py's 5 N pad load at the
# scene's 150 solver iterations (0.006 with the estimates below), so those keep the
# phalanx-mean estimates.
_FINGERS = {
    "index": (0.028, 0.093, 0.0321, 0.045, 0.016),
    "middle": (0.009, 0.097, 0.045, 0.043, 0.016),
    "ring": (-0.010, 0.094, 0.041, 0.042, 0.015),
    "little": (-0.029, 0.086, 0.033, 0.034, 0.014),
}
_THICK = 0.014  # finger segment thickness (palm normal), m

# The thumb chain of the vendor URDF (same file): joint origins (xyz m, rpy rad) of
# thumb_proximal_yaw_joint (in hand_base_link), thumb_proximal_pitch_joint,
# thumb_intermediate_joint, thumb_distal_joint and the thumb_tip point, each in its parent
# link; all thumb joints turn about their frame's z (yaw about -z). The index proximal joint
# and the index_tip point place the thumb relative to the index finger.
_URDF_THUMB = (((-0.01696, -0.0691, -0.02045), (1.5708, -1.5708, 0.0)),
               ((-0.0088099, 0.010892, -0.00925), (1.5708, 0.0, 2.8587)),
               ((0.04407, 0.034553, -0.0008), (0.0, 0.0, 0.0)),
               ((0.020248, 0.010156, -0.0012), (0.0, 0.0, 0.0)),
               ((0.0202, 0.0140, -0.006), (0.0, 0.0, 0.0)))
_URDF_INDEX_PROXIMAL = ((0.00028533, -0.13653, -0.032268), (-3.1067, 0.0, 0.0))
# The links' mid-planes lie off the joint frames along the flexion axis (the URDF's link
# centres of mass and tip points): thumb at z = -8 mm in the pitch frame (tip -0.006 in a
# frame already -0.002 off), index at z = -6 mm (tip -0.005 in a frame -0.001 off).
_URDF_THUMB_MIDPLANE, _URDF_INDEX_MIDPLANE = -0.008, -0.006
# Vendor hand_base_link axes -> this module's base frame: the fingers point along its -y,
# flex towards -x and the thumb sits at -z, so (x, y, z) here = (-x, -z, -y) there.
_URDF_TO_BASE = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
_THUMB_SECTIONS = ((0.018, 0.016), (0.017, 0.015), (0.016, 0.014))  # (width, thickness), m: estimates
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


def _urdf_pose(xyz, rpy) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_euler("xyz", rpy).as_matrix(), xyz  # URDF rpy: fixed x, y, z
    return T


def _thumb_chain() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The vendor thumb at zero joint angles in this module's base frame, placed against the
    index knuckle as in the vendor hand: (yaw joint origin (3,), yaw axis (3,), the pitch,
    intermediate and distal joints and the tip on the thumb's mid-plane (4, 3), the
    flexion axis (3,)), m. Only the thumb-to-index offset carries over: this module's palm
    (wrist to knuckles) is its own estimate."""
    T = [_urdf_pose(*_URDF_THUMB[0])]
    for xyz, rpy in _URDF_THUMB[1:]:
        T.append(T[-1] @ _urdf_pose(xyz, rpy))
    pitch = T[1]
    # joint points moved onto the thumb's mid-plane (pitch-frame z = _URDF_THUMB_MIDPLANE)
    local = [np.linalg.solve(pitch, t[:, 3])[:3] for t in T[1:]]
    pts = np.array([(pitch @ np.r_[x, y, _URDF_THUMB_MIDPLANE, 1.0])[:3] for x, y, _ in local])
    idx = _urdf_pose(*_URDF_INDEX_PROXIMAL)
    knuckle = idx[:3, 3] + idx[:3, 2] * _URDF_INDEX_MIDPLANE
    y, z = _FINGERS["index"][:2]
    shift = np.array([0.0, y, z]) - _URDF_TO_BASE @ knuckle
    return (_URDF_TO_BASE @ T[0][:3, 3] + shift, _URDF_TO_BASE @ -T[0][:3, 2],
            pts @ _URDF_TO_BASE.T + shift, _URDF_TO_BASE @ pitch[:3, 2])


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
    # Thumb: the vendor's chain (see _thumb_chain). Yaw about -z (the palm's long axis) swings
    # it from beside the palm (pad facing the index's radial side) to in front of it; its
    # flexion axis (+y of each thumb frame) then curls it towards the fingers.
    yaw_at, yaw_axis, pts, flex = _thumb_chain()
    dirs = np.diff(pts, axis=0)
    lens = np.linalg.norm(dirs, axis=1)
    rots = [frame(d, np.cross(flex, d)) for d in dirs]  # z along the segment, y the flexion axis
    l1, l2, l3 = lens
    (w1, t1), (w2, t2), (w3, t3) = _THUMB_SECTIONS
    links += [LinkSpec("thumb_yaw_link", 0.015, (Shape("cylinder", (0.009, 0.016)),)),
              segment("thumb_proximal_link", l1, w1, t1, 0.020),
              segment("thumb_intermediate_link", l2, w2, t2, 0.010),
              segment("thumb_distal_link", l3, w3, t3, 0.008)]
    joints += [
        JointSpec("thumb_yaw", "hand_base", "thumb_yaw_link", tuple(yaw_at), axis=tuple(yaw_axis),
                  lower=0.0, upper=THUMB_YAW_MAX, effort=_THUMB_YAW_TORQUE),
        JointSpec("thumb_pitch", "thumb_yaw_link", "thumb_proximal_link", tuple(pts[0] - yaw_at), rots[0],
                  lower=0.0, upper=THUMB_PITCH_MAX, effort=_THUMB_PITCH_TORQUE),
        JointSpec("thumb_intermediate", "thumb_proximal_link", "thumb_intermediate_link", (0.0, 0.0, l1),
                  rots[0].T @ rots[1], lower=0.0, upper=THUMB_INTER_RATIO * THUMB_PITCH_MAX, effort=2.0,
                  mimic=("thumb_pitch", THUMB_INTER_RATIO, 0.0)),
        JointSpec("thumb_distal", "thumb_intermediate_link", "thumb_distal_link", (0.0, 0.0, l2),
                  rots[1].T @ rots[2], lower=0.0, upper=THUMB_DISTAL_RATIO * THUMB_PITCH_MAX, effort=2.0,
                  mimic=("thumb_pitch", THUMB_DISTAL_RATIO, 0.0)),
    ]
    pl, pj = pad_joint("thumb", "thumb_distal_link", l3, t3)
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
