"""Pinch feasibility of a robot hand: can its thumb pad meet a finger's pad face to face?

A tip-to-tip pinch loads the sensed pads only if the two pad centres can coincide while
the pads' outward normals point at each other (180 deg apart). This module searches the
hand's thumb and finger actuators on a grid (every other actuator at its lower limit) and
reports how close the hand gets: the smallest pad-centre distance, and the best facing
angle among postures whose pads are within a contact tolerance. It is kinematic only
(no collision check), so it bounds what retargeting can ask of the hand.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.handmodel import HandKinematics, HandSpec


@dataclass(frozen=True)
class PinchFeasibility:
    """The best thumb-finger pad pinch a hand can form.

    Attributes:
        finger: the thumb's partner finger.
        min_distance_mm: smallest thumb-pad to finger-pad centre distance over the grid, mm.
        angle_at_min_deg: angle between the two pad normals at that posture, deg (180 =
            facing each other).
        best_angle_deg: the largest normal angle among postures with the pad centres
            within ``within_mm``, deg; NaN if none is that close.
        distance_at_best_mm: the pad-centre distance at that posture, mm.
        within_mm: the contact tolerance used, mm.
        actuators_at_best: actuator values ``(n_actuators,)`` rad of that posture (or of the
            closest posture when none is within the tolerance).
    """

    finger: str
    min_distance_mm: float
    angle_at_min_deg: float
    best_angle_deg: float
    distance_at_best_mm: float
    within_mm: float
    actuators_at_best: tuple[float, ...]


def pad_pairs(kin: HandKinematics, a: np.ndarray, finger: str) -> tuple[np.ndarray, np.ndarray]:
    """Thumb-to-``finger`` pad-centre distance (m) and normal angle (deg) for a batch of
    actuator vectors ``a`` ``(n, n_actuators)`` rad; both ``(n,)``."""
    spec = kin.spec
    t, f = spec.fingers.index("thumb"), spec.fingers.index(finger)
    d, ang = np.empty(len(a)), np.empty(len(a))
    for i, ai in enumerate(np.asarray(a, float)):
        pads = kin.pad_frames(kin.joints_from_actuators(ai))
        d[i] = np.linalg.norm(pads[t, :3, 3] - pads[f, :3, 3])
        ang[i] = np.degrees(np.arccos(np.clip(pads[t, :3, 2] @ pads[f, :3, 2], -1.0, 1.0)))
    return d, ang


def pinch_feasibility(spec: HandSpec, finger: str = "index", *, steps: int = 21,
                      within_mm: float = 5.0, thumb_actuators: tuple[str, ...] = ("thumb_yaw", "thumb_pitch"),
                      ) -> PinchFeasibility:
    """Grid-search the thumb actuators and ``finger``'s proximal actuator (``steps`` values
    each, over their limits) for the best pad-to-pad pinch; see :class:`PinchFeasibility`.
    ``within_mm``: how close the pad centres must be to count as touching (a pad is
    16.7 x 8.4 mm, so 5 mm keeps the contact on the pad)."""
    act = list(spec.actuators)
    names = [*thumb_actuators, f"{finger}_proximal"]
    if "thumb" not in spec.fingers or finger not in spec.fingers or finger == "thumb":
        raise ConfigError(f"hand {spec.name}: pinch needs a thumb and a finger among {spec.fingers}, got {finger!r}")
    missing = [n for n in names if n not in act]
    if missing:
        raise ConfigError(f"hand {spec.name}: no actuator(s) {missing}; actuators are {act}")
    if steps < 2 or not within_mm > 0:
        raise ConfigError(f"pinch_feasibility needs steps >= 2 and within_mm > 0, got {steps}, {within_mm}")
    kin = HandKinematics(spec)
    lo, hi = kin.lower, kin.upper
    idx = [act.index(n) for n in names]
    grids = np.meshgrid(*[np.linspace(lo[i], hi[i], steps) for i in idx], indexing="ij")
    a = np.tile(lo, (grids[0].size, 1))
    for i, g in zip(idx, grids):
        a[:, i] = g.ravel()
    d, ang = pad_pairs(kin, a, finger)
    k_min = int(np.argmin(d))
    close = np.flatnonzero(d <= within_mm * 1e-3)
    k_best = int(close[np.argmax(ang[close])]) if close.size else k_min
    return PinchFeasibility(finger, float(d[k_min] * 1e3), float(ang[k_min]),
                            float(ang[k_best]) if close.size else float("nan"), float(d[k_best] * 1e3),
                            float(within_mm), tuple(float(x) for x in a[k_best]))
