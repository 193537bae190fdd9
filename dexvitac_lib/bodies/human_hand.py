"""The operator's right hand: a 20-joint PyBullet model generated from anthropometry.

Frames (the palm link = the wrist, the base of the multibody)
-------------------------------------------------------------
Origin at the wrist joint centre (distal wrist crease). +x runs along the middle finger
(distal), +y towards the thumb (radial), +z out of the back of the hand (dorsal); the
palm faces -z. Every finger segment's own frame has +x along the bone and flexes about
+y (positive flexion moves the tip palmar, -z). Spread (abduction, +) moves a finger
away from the middle finger (the middle finger itself abducts radially, like the index).
The thumb chain is yawed towards the radial side and rolled (pronated) so that its pad
faces the fingers: CMC abduction (+) is palmar abduction, CMC flexion (+) moves the
thumb across the palm.

Each distal phalanx carries a fixed ``{finger}_pad`` link, the HIT LongLin-96 pad
(8 x 16 taxels, 8.4 mm x 16.7 mm = 140 mm^2). Its frame sits at the centre of the pad's
outer face with +z the outward pad normal, +x towards the fingertip (the 16 columns)
and +y across the finger (the 8 rows). The pad is a compliant contact (PyBullet contact
stiffness and damping), which is what the tactile model reads.

Proportions: Buchholz, Armstrong & Goldstein (1992), "Anthropometric data for
describing the kinematics of the human hand", Ergonomics 35(3):261-273 - segment
lengths (joint centre to joint centre, distal segment to the tip) as fractions of hand
length. Hand length 0.19 m and breadth/length 0.45 are typical adult values (e.g.
Zafar et al. 2017: mean male hand length 18.85 cm).
"""
from __future__ import annotations

import hashlib
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pybullet as p

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import ERGONOMICS, ERGONOMICS_RANGE_DEG, FINGERS

# --------------------------------------------------------------------------- joints
_FLEX_JOINTS = ("mcp_abd", "mcp_flex", "pip", "dip")
HUMAN_JOINTS: tuple[str, ...] = ("thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp", "thumb_ip") + tuple(
    f"{f}_{j}" for f in FINGERS[1:] for j in _FLEX_JOINTS
)
"""The 20 hand joints, in ``streams.ERGONOMICS`` order: joint i is measured by Manus
channel ``ERGONOMICS[i]`` (ThumbMCPSpread -> thumb_cmc_abd, ..., PinkyDIPStretch ->
little_dip)."""
ERGONOMICS_TO_JOINT: dict[str, str] = dict(zip(ERGONOMICS, HUMAN_JOINTS))
JOINT_LIMITS_RAD: np.ndarray = np.radians([ERGONOMICS_RANGE_DEG[c] for c in ERGONOMICS])
"""(20, 2) lower, upper limit of each joint, rad: the Manus ergonomics ranges."""

# Buchholz et al. (1992), segment length / hand length. Thumb: metacarpal, proximal,
# distal; fingers: proximal, middle, distal phalanx (the metacarpals are inside the palm).
_THUMB_SEGMENTS = (0.251, 0.196, 0.158)
_FINGER_SEGMENTS = {
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}
# Metacarpal lengths (same source) place each MCP axially: the metacarpal bases sit on
# one carpal line, so a shorter metacarpal puts its MCP closer to the wrist. The middle
# MCP is at hand length minus the middle finger's phalanges.
_METACARPALS = {"index": 0.374, "middle": 0.373, "ring": 0.336, "little": 0.295}
# Radio-ulnar MCP position as a fraction of hand breadth (four equal spaces across the
# knuckles) and the fingers' resting splay, deg (radial +).
_MCP_Y = {"index": 0.33, "middle": 0.11, "ring": -0.11, "little": -0.31}
_REST_SPLAY_DEG = {"index": 4.0, "middle": 0.0, "ring": -4.0, "little": -10.0}
# Finger radii as a fraction of hand length: proximal, middle, distal phalanx (finger
# breadths ~18/17/16 mm for the middle finger at 0.19 m); little finger thinner.
_RADII = {"index": (0.048, 0.044, 0.041), "middle": (0.050, 0.045, 0.042),
          "ring": (0.047, 0.043, 0.040), "little": (0.041, 0.038, 0.036)}
_THUMB_RADII = (0.060, 0.054, 0.047)
# Thumb CMC in the palm frame (fraction of hand length) and the thumb chain's rest yaw
# (radial), palmar pitch and roll (pronation that turns its pad towards the fingers),
# and the tilt of the CMC abduction axis towards the thumb's long axis (the CMC axes are
# oblique, which couples abduction with axial rotation - opposition). Chosen by us so
# that pulp pinches with the index and middle fingers lie inside the Manus ranges.
_THUMB_CMC = (0.12, 0.105, -0.06)
_THUMB_YAW_DEG = 40.0
_THUMB_PITCH_DEG = 30.0
_THUMB_ROLL_DEG = -110.0
_THUMB_ABD_TILT_DEG = -30.0

PINCH_POSES_DEG: dict[str, np.ndarray] = {
    # (20,) joint angles, deg, at which the thumb pad meets the index / middle pad
    # (centres within 2 mm, normals ~40 deg from opposed): a starting point for grasps.
    "index": np.array([33, 7, 0, 0, 0, 63, 20, 0] + [0] * 12, float),
    "middle": np.array([50, 3, 0, 0, 0, 0, 0, 0, 0, 70, 20, 0] + [0] * 8, float),
}

PAD_SIZE_M = (0.0167, 0.0084)
"""Pad size (along the finger = 16 columns, across = 8 rows), m: 140.3 mm^2, the
LongLin-96's ``streams.PAD_AREA_MM2``."""
PAD_THICKNESS_M = 0.005
PAD_PROTRUSION_M = 0.0035
"""How far the pad's outer face stands proud of the distal phalanx capsule, m: larger
than the pad's compression in a firm press (3.3 mm at 20 N on one contact point), so a
pressed pad takes the whole load; it stands for the fingertip pulp plus the sensor."""
HAND_COLLISION_GROUP = 0x40
"""Collision-filter group bit reserved for the hand (the tactile rays skip it)."""
_TISSUE_DENSITY = 1100.0  # kg/m^3, soft tissue + bone


@dataclass(frozen=True)
class HandParams:
    """Size and actuation of the simulated hand.

    Attributes:
        scale: hand length, m (distal wrist crease to the middle fingertip).
        breadth_ratio: hand breadth at the knuckles / hand length.
        position_gain: PyBullet POSITION_CONTROL gain (fraction of the position error
            corrected per step; 0.05 at 1 kHz is a ~20 ms first-order lag).
        velocity_gain: PyBullet velocity gain of the joint motors.
        max_torque_nm: torque limit of the (MCP/CMC, PIP/MCP-thumb, DIP/IP) joints, N m:
            a human finger yields under larger loads (fingertip forces of tens of N).
        pad_stiffness: contact stiffness of a fingertip pad, N/m per contact point
            (fingertip pulp: a few N/mm; a flat press has ~4 points, ~24 N/mm).
        pad_damping: contact damping of a pad, N s/m (a little under critical for a
            fingertip's few grams, so presses settle within ~10 ms).
        friction: lateral friction coefficient of skin and pads.
        wrist_max_force: force limit of the wrist-pose constraint, N.
    """

    scale: float = 0.19
    breadth_ratio: float = 0.45
    position_gain: float = 0.05
    velocity_gain: float = 1.0
    max_torque_nm: tuple[float, float, float] = (3.0, 1.5, 0.8)
    pad_stiffness: float = 6000.0
    pad_damping: float = 5.0
    friction: float = 1.0
    wrist_max_force: float = 300.0

    def __post_init__(self) -> None:
        if not 0.12 <= self.scale <= 0.26:
            raise ConfigError(f"HandParams.scale is the hand length in m (0.12-0.26), got {self.scale}")
        if not 0.3 <= self.breadth_ratio <= 0.6:
            raise ConfigError(f"HandParams.breadth_ratio must be in [0.3, 0.6], got {self.breadth_ratio}")
        if not 0 < self.position_gain <= 1 or self.velocity_gain < 0:
            raise ConfigError("HandParams: position_gain must be in (0, 1], velocity_gain >= 0")
        if len(self.max_torque_nm) != 3 or min(self.max_torque_nm) <= 0:
            raise ConfigError(f"HandParams.max_torque_nm needs 3 positive torques, got {self.max_torque_nm}")
        if self.pad_stiffness <= 0 or self.pad_damping < 0 or self.friction < 0 or self.wrist_max_force <= 0:
            raise ConfigError("HandParams: pad_stiffness, wrist_max_force > 0; pad_damping, friction >= 0")

    @property
    def hand_length(self) -> float:
        """Alias of ``scale``, m."""
        return self.scale


# --------------------------------------------------------------------------- URDF text
def _f(x: float) -> str:
    return f"{x:.6g}"


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


def _inertial(mass: float, com, inertia_diag) -> str:
    ixx, iyy, izz = inertia_diag
    return (f'<inertial><origin xyz="{_v(com)}" rpy="0 0 0"/><mass value="{_f(mass)}"/>'
            f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/></inertial>')


def _capsule_link(name: str, length: float, radius: float, tip: bool) -> str:
    """A phalanx from its proximal joint (x=0) to x=length, as a capsule along +x.

    A distal segment ends at its tip (the cap is inside the length); the others end at
    the next joint centre (their caps overlap the neighbours, which never collide).
    """
    cyl = max(length - 2 * radius, 1e-4) if tip else length
    centre = (length / 2, 0, 0)
    mass = _TISSUE_DENSITY * math.pi * radius**2 * length
    i_axial = mass * radius**2 / 2
    i_trans = mass * (3 * radius**2 + length**2) / 12
    geom = (f'<origin xyz="{_v(centre)}" rpy="0 {_f(math.pi / 2)} 0"/>'
            f'<geometry><capsule radius="{_f(radius)}" length="{_f(cyl)}"/></geometry>')
    return (f'<link name="{name}">{_inertial(mass, centre, (i_axial, i_trans, i_trans))}'
            f'<visual>{geom}<material name="skin"/></visual><collision>{geom}</collision></link>')


def _dummy_link(name: str) -> str:
    """A massless-looking knuckle between two orthogonal joint axes (no geometry)."""
    return f'<link name="{name}">{_inertial(1e-3, (0, 0, 0), (1e-8, 1e-8, 1e-8))}</link>'


def _pad_link(name: str) -> str:
    lx, ly = PAD_SIZE_M
    t = PAD_THICKNESS_M
    mass = _TISSUE_DENSITY * lx * ly * t
    centre = (0, 0, -t / 2)
    geom = f'<origin xyz="{_v(centre)}" rpy="0 0 0"/><geometry><box size="{_v((lx, ly, t))}"/></geometry>'
    inertia = (mass * (ly**2 + t**2) / 12, mass * (lx**2 + t**2) / 12, mass * (lx**2 + ly**2) / 12)
    return (f'<link name="{name}">{_inertial(mass, centre, inertia)}'
            f'<visual>{geom}<material name="pad"/></visual><collision>{geom}</collision></link>')


def _joint(name: str, kind: str, parent: str, child: str, xyz, rpy=(0, 0, 0), axis=(0, 1, 0),
           limit_rad: tuple[float, float] | None = None, effort: float = 1.0) -> str:
    s = f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
    s += f'<origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>'
    if kind == "revolute":
        lo, hi = limit_rad
        s += f'<axis xyz="{_v(axis)}"/><limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{_f(effort)}" velocity="20"/>'
    return s + "</joint>"


def _limits(joint: str) -> tuple[float, float]:
    lo, hi = JOINT_LIMITS_RAD[HUMAN_JOINTS.index(joint)]
    return float(lo), float(hi)


def human_hand_urdf(params: HandParams = HandParams()) -> str:
    """The URDF text of the right hand for ``params`` (deterministic)."""
    L = params.scale
    breadth = params.breadth_ratio * L
    tq = params.max_torque_nm
    x_mcp_middle = L * (1.0 - sum(_FINGER_SEGMENTS["middle"]))
    parts = ['<?xml version="1.0"?>', '<robot name="dexvitac_human_hand_right">',
             '<material name="skin"><color rgba="0.87 0.70 0.58 1"/></material>',
             '<material name="pad"><color rgba="0.15 0.15 0.18 1"/></material>']

    # Palm: a box from the wrist to the knuckles, the base link (frame = wrist).
    palm_len, palm_th = x_mcp_middle + 0.02 * L, 0.15 * L
    palm_c = (palm_len / 2, 0.02 * breadth, -0.01 * L)
    palm_size = (palm_len, breadth, palm_th)
    m = _TISSUE_DENSITY * palm_len * breadth * palm_th
    pi = (m * (breadth**2 + palm_th**2) / 12, m * (palm_len**2 + palm_th**2) / 12, m * (palm_len**2 + breadth**2) / 12)
    geom = f'<origin xyz="{_v(palm_c)}" rpy="0 0 0"/><geometry><box size="{_v(palm_size)}"/></geometry>'
    parts.append(f'<link name="palm">{_inertial(m, palm_c, pi)}<visual>{geom}<material name="skin"/></visual>'
                 f'<collision>{geom}</collision></link>')

    # Thumb: CMC (abduction, then flexion), MCP, IP, pad.
    cmc = tuple(c * L for c in _THUMB_CMC)
    (l1, l2, l3), (r1, r2, r3) = (tuple(s * L for s in _THUMB_SEGMENTS), tuple(r * L for r in _THUMB_RADII))
    tilt = math.radians(_THUMB_ABD_TILT_DEG)
    abd_axis = (math.sin(tilt), 0.0, math.cos(tilt))
    rpy = (math.radians(_THUMB_ROLL_DEG), math.radians(_THUMB_PITCH_DEG), math.radians(_THUMB_YAW_DEG))
    parts += [
        _dummy_link("thumb_cmc"),
        _capsule_link("thumb_metacarpal", l1, r1, tip=False),
        _capsule_link("thumb_proximal", l2, r2, tip=False),
        _capsule_link("thumb_distal", l3, r3, tip=True),
        _pad_link("thumb_pad"),
        _joint("thumb_cmc_abd", "revolute", "palm", "thumb_cmc", cmc, rpy, abd_axis, _limits("thumb_cmc_abd"), tq[0]),
        _joint("thumb_cmc_flex", "revolute", "thumb_cmc", "thumb_metacarpal", (0, 0, 0), axis=(0, 1, 0),
               limit_rad=_limits("thumb_cmc_flex"), effort=tq[0]),
        _joint("thumb_mcp", "revolute", "thumb_metacarpal", "thumb_proximal", (l1, 0, 0),
               limit_rad=_limits("thumb_mcp"), effort=tq[1]),
        _joint("thumb_ip", "revolute", "thumb_proximal", "thumb_distal", (l2, 0, 0),
               limit_rad=_limits("thumb_ip"), effort=tq[2]),
        _joint("thumb_pad_fixed", "fixed", "thumb_distal", "thumb_pad", _pad_origin(l3, r3), (math.pi, 0, 0)),
    ]

    for f in FINGERS[1:]:
        lp, lm, ld = (s * L for s in _FINGER_SEGMENTS[f])
        rp, rm, rd = (r * L for r in _RADII[f])
        x_mcp = x_mcp_middle - L * (_METACARPALS["middle"] - _METACARPALS[f])
        mcp = (x_mcp, _MCP_Y[f] * breadth, 0.0)
        abd_axis = (0, 0, 1) if f in ("index", "middle") else (0, 0, -1)  # away from the middle finger
        parts += [
            _dummy_link(f"{f}_knuckle"),
            _capsule_link(f"{f}_proximal", lp, rp, tip=False),
            _capsule_link(f"{f}_middle", lm, rm, tip=False),
            _capsule_link(f"{f}_distal", ld, rd, tip=True),
            _pad_link(f"{f}_pad"),
            _joint(f"{f}_mcp_abd", "revolute", "palm", f"{f}_knuckle", mcp, (0, 0, math.radians(_REST_SPLAY_DEG[f])),
                   abd_axis, _limits(f"{f}_mcp_abd"), tq[0]),
            _joint(f"{f}_mcp_flex", "revolute", f"{f}_knuckle", f"{f}_proximal", (0, 0, 0),
                   limit_rad=_limits(f"{f}_mcp_flex"), effort=tq[0]),
            _joint(f"{f}_pip", "revolute", f"{f}_proximal", f"{f}_middle", (lp, 0, 0),
                   limit_rad=_limits(f"{f}_pip"), effort=tq[1]),
            _joint(f"{f}_dip", "revolute", f"{f}_middle", f"{f}_distal", (lm, 0, 0),
                   limit_rad=_limits(f"{f}_dip"), effort=tq[2]),
            _joint(f"{f}_pad_fixed", "fixed", f"{f}_distal", f"{f}_pad", _pad_origin(ld, rd), (math.pi, 0, 0)),
        ]
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def _pad_origin(length: float, radius: float) -> tuple[float, float, float]:
    """Pad-face centre in the distal phalanx frame: on the palmar side (-z), as close to
    the tip as the pad's length allows."""
    x = max(length - PAD_SIZE_M[0] / 2 - 0.1 * radius, PAD_SIZE_M[0] / 2)
    return (x, 0.0, -(radius + PAD_PROTRUSION_M))


def build_human_hand_urdf(params: HandParams = HandParams(), out_dir: str | Path | None = None) -> Path:
    """Write the hand's URDF into ``out_dir`` (default: a per-user temp folder).

    The file name carries a hash of ``params``, so equal params share one file; it is
    written atomically (safe with parallel workers).

    Returns:
        the path of the ``.urdf`` file.
    """
    text = human_hand_urdf(params)
    if out_dir is None:
        out_dir = Path(tempfile.gettempdir()) / f"dexvitac_sim_{getattr(os, 'getuid', lambda: 0)()}"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha1(repr(sorted(asdict(params).items())).encode()).hexdigest()[:12]
    path = out / f"human_hand_right_{digest}.urdf"
    if not path.exists() or path.read_text() != text:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- mounts
def _frame_from_axes(x, y, z) -> tuple[float, float, float, float]:
    """Quaternion xyzw of the rotation whose columns are the unit axes x, y, z."""
    from scipy.spatial.transform import Rotation

    m = np.column_stack([x, y, z])
    return tuple(float(v) for v in Rotation.from_matrix(m).as_quat())


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _camera_mount(params: HandParams) -> tuple[tuple, tuple]:
    """Fisheye mount in the wrist frame: below (palmar) and behind the wrist, the optical
    axis (+z) through the middle fingertip of the flat hand, image up (-y) dorsal."""
    L = params.scale
    pos = np.array([-0.12 * L, 0.0, -0.30 * L])
    tip = np.array([L, 0.0, -0.02 * L])
    z = _unit(tip - pos)
    x = np.array([0.0, -1.0, 0.0])  # image right = ulnar side (z lies in the x-z plane)
    y = np.cross(z, x)  # image down = palmar side
    return tuple(pos), _frame_from_axes(x, y, z)


def t265_mount_in_wrist(params: HandParams) -> tuple[tuple, tuple]:
    """T265 on the back of the wrist, looking forward along the fingers: T265 axes
    (+X right = ulnar, +Y up = dorsal, +Z back = towards the forearm)."""
    L = params.scale
    pos = (0.10 * L, 0.0, 0.13 * L)
    return pos, _frame_from_axes([0, -1, 0], [0, 0, 1], [-1, 0, 0])


def _floats(v) -> list[float]:
    """A vector as Python floats (an array's tolist: the same numbers, cheaper than a map)."""
    return v.tolist() if isinstance(v, np.ndarray) and v.dtype == np.float64 else [float(x) for x in v]


# --------------------------------------------------------------------------- the hand
class HumanHand:
    """The right hand in a PyBullet world, moved by its wrist and joint targets.

    The palm (wrist) is a free base held by a fixed constraint with a force limit, so
    the hand meets the world physically; the 20 joints are position-controlled with
    torque limits (they yield when pushed hard, as a finger does).

    Args:
        client: PyBullet client id (see :func:`dexvitac_lib.sim.world.connect`).
        params: size and actuation.
        base_pos: initial wrist position, m (world).
        base_quat: initial wrist orientation, quaternion xyzw (world).
        urdf_dir: where to write the URDF (default: a temp folder).
    """

    def __init__(self, client: int, params: HandParams = HandParams(), base_pos=(0.0, 0.0, 0.3),
                 base_quat=(0.0, 0.0, 0.0, 1.0), urdf_dir: str | Path | None = None):
        self.client = client
        self.params = params
        path = build_human_hand_urdf(params, urdf_dir)
        self.body = p.loadURDF(str(path), basePosition=base_pos, baseOrientation=base_quat, useFixedBase=False,
                               flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        # PyBullet's base pose is its inertial (COM) frame; we speak of the wrist frame.
        info = p.getDynamicsInfo(self.body, -1, physicsClientId=client)
        self._com_in_wrist = (tuple(info[3]), tuple(info[4]))
        self._wrist_in_com = p.invertTransform(*self._com_in_wrist)
        self._set_wrist_now(base_pos, base_quat)

        names = {p.getJointInfo(self.body, j, physicsClientId=client)[1].decode(): j
                 for j in range(p.getNumJoints(self.body, physicsClientId=client))}
        self.joint_names: tuple[str, ...] = HUMAN_JOINTS
        self.joint_index = np.array([names[n] for n in HUMAN_JOINTS])
        self._joint_list = self.joint_index.tolist()
        self.pad_link: dict[str, int] = {f: names[f"{f}_pad_fixed"] for f in FINGERS}
        self.limits = JOINT_LIMITS_RAD.copy()
        tq = params.max_torque_nm
        # (spread, flexion) at MCP/CMC share the strongest limit; then PIP (thumb MCP), DIP (IP).
        self._max_torque = [tq[(0, 0, 1, 2)[i % 4]] for i in range(len(HUMAN_JOINTS))]

        for link in range(-1, p.getNumJoints(self.body, physicsClientId=client)):
            p.changeDynamics(self.body, link, lateralFriction=params.friction, physicsClientId=client)
            p.setCollisionFilterGroupMask(self.body, link, HAND_COLLISION_GROUP, 0xFFFF, physicsClientId=client)
        for link in self.pad_link.values():
            p.changeDynamics(self.body, link, contactStiffness=params.pad_stiffness,
                             contactDamping=params.pad_damping, physicsClientId=client)
        for j in range(p.getNumJoints(self.body, physicsClientId=client)):  # no default velocity motors
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0.0, physicsClientId=client)

        self._constraint = p.createConstraint(
            self.body, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0),
            parentFramePosition=self._wrist_in_com[0], childFramePosition=base_pos,
            parentFrameOrientation=self._wrist_in_com[1], childFrameOrientation=base_quat,
            physicsClientId=client)
        p.changeConstraint(self._constraint, base_pos, base_quat, maxForce=params.wrist_max_force,
                           physicsClientId=client)
        self._targets = np.zeros(len(HUMAN_JOINTS))
        n = len(HUMAN_JOINTS)
        self._gains = ([params.position_gain] * n, [params.velocity_gain] * n)
        self.set_joint_targets(self._targets)

    # ---------------------------------------------------------------- wrist
    def _set_wrist_now(self, pos, quat) -> None:
        com = p.multiplyTransforms(pos, quat, *self._com_in_wrist)
        p.resetBasePositionAndOrientation(self.body, com[0], com[1], physicsClientId=self.client)

    def set_wrist_pose(self, pos, quat_xyzw) -> None:
        """Command the wrist pose (world, m and xyzw); the constraint pulls the hand there
        with at most ``params.wrist_max_force`` N, so contacts push back."""
        p.changeConstraint(self._constraint, _floats(pos), _floats(quat_xyzw),
                           maxForce=self.params.wrist_max_force, physicsClientId=self.client)

    def wrist_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Actual wrist pose: position (3,) m, quaternion (4,) xyzw, world."""
        com = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        pos, quat = p.multiplyTransforms(com[0], com[1], *self._wrist_in_com)
        return np.array(pos), np.array(quat)

    def wrist_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear (3,) m/s of the palm's centre of mass and angular (3,) rad/s velocity, world."""
        lin, ang = p.getBaseVelocity(self.body, physicsClientId=self.client)
        return np.array(lin), np.array(ang)

    def wrist_constraint_force(self) -> np.ndarray:
        """What the wrist constraint applies this step (PyBullet's constraint state)."""
        return np.array(p.getConstraintState(self._constraint, physicsClientId=self.client))

    # ---------------------------------------------------------------- joints
    def set_joint_targets(self, q) -> None:
        """Position targets for the 20 joints, rad, ``HUMAN_JOINTS`` order (clipped to the limits)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (len(HUMAN_JOINTS),):
            raise ValueError(f"expected ({len(HUMAN_JOINTS)},) joint targets, got shape {q.shape}")
        self._targets = np.minimum(np.maximum(q, self.limits[:, 0]), self.limits[:, 1])  # = np.clip, cheaper
        kp, kd = self._gains
        p.setJointMotorControlArray(
            self.body, self._joint_list, p.POSITION_CONTROL, targetPositions=self._targets.tolist(),
            forces=self._max_torque, positionGains=kp, velocityGains=kd, physicsClientId=self.client)

    def joint_targets(self) -> np.ndarray:
        """(20,) current (clipped) joint targets, rad."""
        return self._targets.copy()

    def joint_angles(self) -> np.ndarray:
        """(20,) joint angles, rad, ``HUMAN_JOINTS`` order."""
        states = p.getJointStates(self.body, self._joint_list, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def joint_velocities(self) -> np.ndarray:
        """(20,) joint velocities, rad/s."""
        states = p.getJointStates(self.body, self.joint_index.tolist(), physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def reset(self, pos=None, quat=None, q=None) -> None:
        """Teleport (no physics) the wrist and/or joints, and hold them there: for scene
        set-up, never during an episode."""
        if pos is not None or quat is not None:
            cur = self.wrist_pose()
            pos = cur[0] if pos is None else pos
            quat = cur[1] if quat is None else quat
            self._set_wrist_now(pos, quat)
            p.resetBaseVelocity(self.body, (0, 0, 0), (0, 0, 0), physicsClientId=self.client)
            self.set_wrist_pose(pos, quat)
        if q is not None:
            q = np.clip(np.asarray(q, float), self.limits[:, 0], self.limits[:, 1])
            for j, v in zip(self.joint_index, q):
                p.resetJointState(self.body, int(j), float(v), 0.0, physicsClientId=self.client)
            self.set_joint_targets(q)

    # ---------------------------------------------------------------- frames
    def link_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World pose of a link's URDF frame: position (3,), quaternion (4,) xyzw."""
        s = p.getLinkState(self.body, link, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(s[4]), np.array(s[5])

    def pad_frame(self, finger: str) -> tuple[np.ndarray, np.ndarray]:
        """Pose of a fingertip pad: the centre of its outer face, +z the outward normal,
        +x towards the fingertip (taxel columns), +y across (rows)."""
        if finger not in self.pad_link:
            raise ValueError(f"unknown finger {finger!r}; expected one of {FINGERS}")
        return self.link_pose(self.pad_link[finger])

    def _mounted(self, mount) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.wrist_pose()
        wp, wq = p.multiplyTransforms(pos, quat, *mount)
        return np.array(wp), np.array(wq)

    def camera_mount_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the first-person fisheye: +z optical axis (through the middle
        fingertip of the flat hand), +x image right, +y image down."""
        return self._mounted(self._mounts[0])

    def t265_mount_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the T265 on the back of the wrist, in T265 axes (+X right,
        +Y up, +Z back; it looks along -Z, forward over the fingers)."""
        return self._mounted(self._mounts[1])

    @cached_property
    def _mounts(self) -> tuple[tuple, tuple]:
        """(camera, T265) mounts in the wrist frame: fixed by ``params``, so worked out once
        (a scipy rotation per 200 Hz pose sample cost more than the sample itself)."""
        return _camera_mount(self.params), t265_mount_in_wrist(self.params)
