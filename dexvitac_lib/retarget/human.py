"""F_H: glove ergonomics -> human joint angles -> fingertip pads in the wrist frame.

The human half of paper Eq. 1, ``q = F_R(F_H(h))``:

1. :func:`ergonomics_to_joints` - Manus ergonomics ``(N, 20)`` deg -> joint angles
   ``(N, 20)`` rad in ``sim.human_hand.HUMAN_JOINTS`` order (= ``streams.ERGONOMICS``
   order: Manus channel i measures joint i, both positive in flexion / abduction). The
   operator's glove calibration is inverted (``q = (value - offset) / scale``; nominal =
   identity, i.e. a plain deg -> rad), then clipped to the hand's joint limits. Glove
   dropouts - a frame with any non-finite value - hold the last good frame and are
   flagged.
2. :class:`HumanKinematics` - forward kinematics of the operator's hand model, derived
   from the very URDF text that :func:`sim.human_hand.human_hand_urdf` generates (parsed,
   not re-typed, so the two cannot drift apart) and vectorised over frames: one batched
   4x4 product per joint for all N frames at once. Pad frames are those of
   ``HumanHand.pad_frame`` (centre of the pad's outer face, +z the outward normal),
   expressed in the wrist frame (+x distal, +y radial, +z dorsal).

:func:`f_h` chains both. A test checks the FK against PyBullet's on the loaded hand.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.human_hand import HUMAN_JOINTS, JOINT_LIMITS_RAD, HandParams, human_hand_urdf
from dexvitac_lib.bodies.glove import GloveCalibration
from dexvitac_lib.io.streams import ERGONOMICS, FINGERS


# ---------------------------------------------------------------- glove -> joints ----
def held_frames(ergonomics_deg: np.ndarray) -> np.ndarray:
    """(N,) bool: frames with any non-finite value (a glove dropout / no glove match)."""
    e = np.asarray(ergonomics_deg, float)
    if e.ndim != 2 or e.shape[1] != len(ERGONOMICS):
        raise ConfigError(f"glove ergonomics must be (N, {len(ERGONOMICS)}) deg, got shape {e.shape}")
    return ~np.isfinite(e).all(axis=1)


def frozen_frames(ergonomics_deg: np.ndarray) -> np.ndarray:
    """(N,) bool: frames repeating the previous frame exactly in all 20 channels.

    When its radio link drops, Manus Core keeps publishing the last values it received;
    a live glove's sensor noise never repeats all 20 values bit for bit, so an exact
    repeat marks a frozen (held) stretch."""
    e = np.asarray(ergonomics_deg, float)
    out = np.zeros(len(e), bool)
    if len(e) > 1:
        out[1:] = np.all(e[1:] == e[:-1], axis=1) & np.isfinite(e[1:]).all(axis=1)
    return out


def ergonomics_to_joints(ergonomics_deg: np.ndarray, calibration: GloveCalibration | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Glove ergonomics -> human joint angles.

    Args:
        ergonomics_deg: (N, 20) Manus ergonomics, deg, ``streams.ERGONOMICS`` order; NaN
            where the glove gave nothing.
        calibration: the operator's glove calibration (value = scale * angle + offset);
            None = nominal (scale 1, offset 0).
    Returns:
        q (N, 20) rad, ``HUMAN_JOINTS`` order, within ``JOINT_LIMITS_RAD``; and held (N,)
        bool, frames that were not finite and repeat the last good frame (frames before
        the first good one take the first good one).
    Raises:
        ConfigError: bad shape, or no finite frame at all.
    """
    e = np.asarray(ergonomics_deg, float)
    held = held_frames(e)
    if held.all():
        raise ConfigError(f"glove: none of the {len(e)} frames has finite ergonomics values")
    cal = calibration or GloveCalibration.identity()
    deg = (e - np.asarray(cal.offset_deg)) / np.asarray(cal.scale)
    good = np.flatnonzero(~held)
    src = np.maximum.accumulate(np.where(held, 0, np.arange(len(e))))
    src[: good[0]] = good[0]  # leading dropouts take the first good frame
    q = np.radians(deg[src])
    return np.clip(q, JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1]), held


# ----------------------------------------------------------------- kinematics ----
def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF rpy (fixed axes x, then y, then z) -> rotation matrix."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _floats(text: str | None, n: int, default: float = 0.0) -> list[float]:
    return [float(v) for v in text.split()] if text else [default] * n


@dataclass(frozen=True)
class _Joint:
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) joint frame in the parent link frame
    axis: np.ndarray  # (3,) unit, in the joint frame; zeros for a fixed joint
    q_index: int  # column of q, -1 for a fixed joint


class HumanKinematics:
    """Batched forward kinematics of the human hand model.

    Args:
        params: the hand's size (the URDF is generated from it).
        urdf_text: an explicit URDF (default: ``human_hand_urdf(params)``).
    """

    def __init__(self, params: HandParams = HandParams(), urdf_text: str | None = None):
        self.params = params
        root = ET.fromstring(urdf_text or human_hand_urdf(params))
        joints = []
        for j in root.findall("joint"):
            o = j.find("origin")
            T = np.eye(4)
            if o is not None:
                T[:3, :3] = _rpy_matrix(*_floats(o.get("rpy"), 3))
                T[:3, 3] = _floats(o.get("xyz"), 3)
            name, kind = j.get("name"), j.get("type")
            if kind == "revolute":
                ax = j.find("axis")
                axis = np.asarray(_floats(ax.get("xyz") if ax is not None else None, 3, 1.0))
                axis = axis / np.linalg.norm(axis)
                if name not in HUMAN_JOINTS:
                    raise ConfigError(f"human hand URDF: revolute joint {name!r} is not one of HUMAN_JOINTS")
                qi = HUMAN_JOINTS.index(name)
            elif kind == "fixed":
                axis, qi = np.zeros(3), -1
            else:
                raise ConfigError(f"human hand URDF: joint {name!r} of type {kind!r} not supported")
            joints.append(_Joint(j.find("parent").get("link"), j.find("child").get("link"), T, axis, qi))
        children = {j.child for j in joints}
        roots = [ln.get("name") for ln in root.findall("link") if ln.get("name") not in children]
        if len(roots) != 1:
            raise ConfigError(f"human hand URDF must have one root link, found {roots}")
        self.base = roots[0]
        # parent-before-child order
        order, known = [], {self.base}
        pending = list(joints)
        while pending:
            ready = [j for j in pending if j.parent in known]
            if not ready:
                raise ConfigError("human hand URDF: joints do not form a tree")
            for j in ready:
                order.append(j)
                known.add(j.child)
                pending.remove(j)
        self._joints = order
        self.links = (self.base,) + tuple(j.child for j in order)
        self.pad_links = tuple(f"{f}_pad" for f in FINGERS)
        missing = [ln for ln in self.pad_links if ln not in self.links]
        if missing:
            raise ConfigError(f"human hand URDF lacks pad links {missing}")

    def link_frames(self, q: np.ndarray, links: tuple[str, ...] | None = None) -> np.ndarray:
        """Frames of ``links`` (default all, ``self.links`` order) in the wrist frame.

        Args:
            q: (N, 20) or (20,) joint angles, rad, ``HUMAN_JOINTS`` order.
        Returns:
            (N, n_links, 4, 4) (or (n_links, 4, 4) for a single q).
        """
        q = np.asarray(q, float)
        single = q.ndim == 1
        Q = np.atleast_2d(q)
        if Q.shape[1] != len(HUMAN_JOINTS):
            raise ConfigError(f"joint angles must be (N, {len(HUMAN_JOINTS)}), got {q.shape}")
        n = len(Q)
        frames = {self.base: np.broadcast_to(np.eye(4), (n, 4, 4))}
        for j in self._joints:
            T = frames[j.parent] @ j.origin
            if j.q_index >= 0:
                R = _rotations(j.axis, Q[:, j.q_index])
                T = T.copy()
                T[:, :3, :3] = T[:, :3, :3] @ R
            frames[j.child] = T
        out = np.stack([frames[ln] for ln in (links or self.links)], axis=1)
        return out[0] if single else out

    def segments(self, q: np.ndarray) -> np.ndarray:
        """Bone segments for drawing, one per joint whose ends differ: ``(n, 2, 3)``
        parent-frame origin -> child-frame origin (m, wrist frame) for one ``q`` (20,)."""
        F = dict(zip(self.links, self.link_frames(np.asarray(q, float))))
        bones = [(F[j.parent][:3, 3], F[j.child][:3, 3]) for j in self._joints]
        return np.array([b for b in bones if np.linalg.norm(b[1] - b[0]) > 1e-6])

    def pad_frames(self, q: np.ndarray) -> np.ndarray:
        """Pad frames (N, 5, 4, 4) in the wrist frame, ``streams.FINGERS`` order."""
        return self.link_frames(q, self.pad_links)

    def fingertips(self, q: np.ndarray) -> np.ndarray:
        """Pad-face centres (N, 5, 3) m in the wrist frame (the retargeting keypoints)."""
        return self.pad_frames(q)[..., :3, 3]


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues: (N,) angles about one unit axis -> (N, 3, 3)."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angles)[:, None, None], (1.0 - np.cos(angles))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


@lru_cache(maxsize=8)
def human_kinematics(params: HandParams = HandParams()) -> HumanKinematics:
    """A cached :class:`HumanKinematics` per hand size."""
    return HumanKinematics(params)


# ----------------------------------------------------------------------- F_H ----
@dataclass
class HumanHandState:
    """F_H over N frames.

    q: (N, 20) rad joint angles. tips: (N, 5, 3) m pad centres in the wrist frame
    (``streams.FINGERS`` order). normals: (N, 5, 3) outward pad normals (unit).
    held: (N,) bool glove dropout frames (previous frame held).
    """

    q: np.ndarray
    tips: np.ndarray
    normals: np.ndarray
    held: np.ndarray


def f_h(ergonomics_deg: np.ndarray, params: HandParams = HandParams(),
        calibration: GloveCalibration | None = None) -> HumanHandState:
    """F_H: glove ergonomics (N, 20) deg -> :class:`HumanHandState` (joint angles and pad
    positions of the operator's hand of size ``params``)."""
    q, held = ergonomics_to_joints(ergonomics_deg, calibration)
    pads = human_kinematics(params).pad_frames(q)
    return HumanHandState(q, pads[..., :3, 3], pads[..., :3, 2], held)
