"""A robot hand as a kinematic tree: spec, URDF text, fast numpy kinematics, physics load.

One :class:`HandSpec` is the single source of truth for a generated hand: the URDF that
PyBullet loads and the numpy forward kinematics that the retargeting solver runs are both
derived from it, so they cannot drift apart (a test checks them against each other).

Conventions (all hands):
- Hand base frame: origin at the wrist flange, +z distal (towards the fingertips), +x the
  palm normal (out of the palm, volar), +y towards the thumb (a right hand).
- Joint angles in rad, lengths in m. Positive flexion curls a finger towards +x (volar).
- Actuators ``a`` (what the hand is commanded with) drive the movable joints linearly:
  ``q = C @ a + b`` (``C``: ``(n_joints, n_actuators)``, ``b``: ``(n_joints,)``). An
  uncoupled hand has ``C = I``, ``b = 0``. Coupled joints carry a URDF ``<mimic>`` tag for
  other tools; PyBullet ignores it, so :class:`SimHand` enforces couplings with gear
  constraints.
- Every finger ends in a pad link ``<finger>_pad`` whose frame is the LongLin-96 pad frame:
  origin at the centre of the pad's outer surface, +z out of the pad (the contact normal),
  +x along the finger (distal), 8 x 16 taxels spanning x (16) and y (8). The fingertip
  keypoint used by retargeting is that pad centre.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.human_hand import PAD_THICKNESS_M as HUMAN_PAD_THICKNESS_M
from dexvitac_lib.bodies.pads import PadGeometry
from dexvitac_lib.io.streams import PAD_AREA_MM2

# LongLin-96 pad: the same geometry as the human rig's (dexvitac_lib.sim.tactile.PadGeometry,
# 8 x 16 taxels over 140 mm^2) and the same pad thickness, so the tactile model is shared.
PAD = PadGeometry()
PAD_ROWS, PAD_COLS = PAD.rows, PAD.cols
PAD_AREA_M2 = PAD_AREA_MM2 * 1e-6
PAD_SIZE_M = (PAD.length_m, PAD.width_m)  # (along the finger = x, across = y)
PAD_THICKNESS_M = HUMAN_PAD_THICKNESS_M
PAD_PROUD_M = 0.001  # the pad's outer face stands this far out of the segment's palm face

FINGERS = ("thumb", "index", "middle", "ring", "little")


@dataclass(frozen=True)
class Shape:
    """A primitive collision/visual shape in its link frame.

    kind: "box" (size = full extents x, y, z) or "cylinder" (size = (radius, length), axis z)
    or "sphere" (size = (radius,)); xyz/rpy: its pose in the link frame (m, rad).
    """

    kind: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        n = {"box": 3, "cylinder": 2, "sphere": 1}.get(self.kind)
        if n is None or len(self.size) != n or min(self.size) <= 0:
            raise ConfigError(f"shape {self.kind!r} with size {self.size} is not valid")


@dataclass(frozen=True)
class LinkSpec:
    """A rigid link: name, mass (kg), shapes (collision = visual)."""

    name: str
    mass: float
    shapes: tuple[Shape, ...] = ()
    rgba: tuple[float, float, float, float] = (0.75, 0.75, 0.78, 1.0)


@dataclass(frozen=True)
class JointSpec:
    """A joint: ``child``'s frame = ``parent``'s frame * origin(xyz, rot) * Rot(axis, q).

    kind: "revolute" or "fixed"; rot: (3, 3) rotation of the joint frame in the parent
    frame; axis: unit vector in the joint (= child) frame; lower/upper: rad;
    mimic: (driving joint, multiplier, offset) for a coupled joint, None otherwise.
    """

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    kind: str = "revolute"
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    lower: float = 0.0
    upper: float = 0.0
    effort: float = 5.0
    velocity: float = 3.0
    mimic: tuple[str, float, float] | None = None


@dataclass(frozen=True)
class HandSpec:
    """A generated hand.

    base: the root link name; links/joints: the tree (joints in any parent-before-child
    order); actuators: names, one per actuated (non-mimic) revolute joint, in command order;
    fingers: the fingers this hand has (subset of :data:`FINGERS`, in keypoint order);
    hand_length_m: wrist flange to extended middle (or longest) fingertip, used to scale
    human fingertip targets.
    """

    name: str
    base: str
    links: tuple[LinkSpec, ...]
    joints: tuple[JointSpec, ...]
    actuators: tuple[str, ...]
    fingers: tuple[str, ...]
    hand_length_m: float

    def __post_init__(self):
        names = {ln.name for ln in self.links}
        if self.base not in names:
            raise ConfigError(f"hand {self.name}: base link {self.base!r} not among the links")
        seen = {self.base}
        jn = {j.name: j for j in self.joints}
        for j in self.joints:
            if j.parent not in seen:
                raise ConfigError(f"hand {self.name}: joint {j.name} listed before its parent {j.parent}")
            if j.child not in names:
                raise ConfigError(f"hand {self.name}: joint {j.name} has unknown child {j.child}")
            seen.add(j.child)
            if j.kind == "revolute" and not j.lower <= j.upper:
                raise ConfigError(f"hand {self.name}: joint {j.name} limits {j.lower} > {j.upper}")
            if j.mimic and (j.mimic[0] not in jn or jn[j.mimic[0]].mimic):
                raise ConfigError(f"hand {self.name}: joint {j.name} mimics {j.mimic[0]}, not an actuated joint")
        for a in self.actuators:
            if a not in jn or jn[a].kind != "revolute" or jn[a].mimic:
                raise ConfigError(f"hand {self.name}: actuator {a!r} is not an actuated revolute joint")
        for f in self.fingers:
            if f"{f}_pad" not in names:
                raise ConfigError(f"hand {self.name}: finger {f} has no pad link {f}_pad")

    # -- derived views ----------------------------------------------------------------
    @property
    def movable(self) -> tuple[str, ...]:
        """Names of the revolute joints, in spec order (the joint vector ``q``)."""
        return tuple(j.name for j in self.joints if j.kind == "revolute")

    def coupling(self) -> tuple[np.ndarray, np.ndarray]:
        """``(C, b)`` with ``q = C @ a + b``; shapes ``(n_joints, n_actuators)``, ``(n_joints,)``."""
        mov = self.movable
        C = np.zeros((len(mov), len(self.actuators)))
        b = np.zeros(len(mov))
        jn = {j.name: j for j in self.joints}
        for i, name in enumerate(mov):
            j = jn[name]
            src, mult, off = j.mimic if j.mimic else (name, 1.0, 0.0)
            C[i, self.actuators.index(src)] = mult
            b[i] = off
        return C, b

    def actuator_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper actuator limits (rad), each ``(n_actuators,)``."""
        jn = {j.name: j for j in self.joints}
        return (np.array([jn[a].lower for a in self.actuators]),
                np.array([jn[a].upper for a in self.actuators]))


# ---------------------------------------------------------------------------- URDF ----
def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _rpy(rot: np.ndarray) -> tuple[float, float, float]:
    # URDF rpy = fixed-axis roll about x, then pitch about y, then yaw about z. At pitch
    # +-90 deg scipy warns of gimbal lock; the angles it returns still give ``rot``.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return tuple(Rotation.from_matrix(rot).as_euler("xyz"))


def _geometry(s: Shape) -> str:
    if s.kind == "box":
        return f'<box size="{_f(s.size)}"/>'
    if s.kind == "cylinder":
        return f'<cylinder radius="{s.size[0]:.6g}" length="{s.size[1]:.6g}"/>'
    return f'<sphere radius="{s.size[0]:.6g}"/>'


def _inertia(link: LinkSpec) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Centre of mass and diagonal inertia of a link: a solid box bounding its first shape."""
    if not link.shapes:
        return (0.0, 0.0, 0.0), (1e-7, 1e-7, 1e-7)
    s = link.shapes[0]
    ext = {"box": lambda z: z, "cylinder": lambda z: (2 * z[0], 2 * z[0], z[1]),
           "sphere": lambda z: (2 * z[0],) * 3}[s.kind](s.size)
    ext = np.abs(Rotation.from_euler("xyz", s.rpy).as_matrix()) @ np.asarray(ext)
    m = link.mass
    i = (m / 12 * (ext[1] ** 2 + ext[2] ** 2), m / 12 * (ext[0] ** 2 + ext[2] ** 2),
         m / 12 * (ext[0] ** 2 + ext[1] ** 2))
    return s.xyz, tuple(max(v, 1e-8) for v in i)


def urdf_text(spec: HandSpec) -> str:
    """The URDF of ``spec`` (primitive shapes only; couplings as ``<mimic>`` tags)."""
    out = ['<?xml version="1.0"?>', f"<robot name={quoteattr(spec.name)}>",
           "  <!-- generated by dexvitac_lib.retarget from published kinematic facts -->"]
    for ln in spec.links:
        com, (ixx, iyy, izz) = _inertia(ln)
        out += [f"  <link name={quoteattr(ln.name)}>",
                f'    <inertial><origin xyz="{_f(com)}" rpy="0 0 0"/><mass value="{ln.mass:.6g}"/>'
                f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>']
        for s in ln.shapes:
            org = f'<origin xyz="{_f(s.xyz)}" rpy="{_f(s.rpy)}"/>'
            out += [f"    <visual>{org}<geometry>{_geometry(s)}</geometry>"
                    f'<material name="{ln.name}_mat"><color rgba="{_f(ln.rgba)}"/></material></visual>',
                    f"    <collision>{org}<geometry>{_geometry(s)}</geometry></collision>"]
        out.append("  </link>")
    for j in spec.joints:
        out += [f"  <joint name={quoteattr(j.name)} type={quoteattr(j.kind)}>",
                f'    <parent link={quoteattr(j.parent)}/><child link={quoteattr(j.child)}/>',
                f'    <origin xyz="{_f(j.xyz)}" rpy="{_f(_rpy(np.asarray(j.rot)))}"/>']
        if j.kind == "revolute":
            out += [f'    <axis xyz="{_f(j.axis)}"/>',
                    f'    <limit lower="{j.lower:.6g}" upper="{j.upper:.6g}" effort="{j.effort:.6g}" '
                    f'velocity="{j.velocity:.6g}"/>']
            if j.mimic:
                out.append(f'    <mimic joint={quoteattr(j.mimic[0])} multiplier="{j.mimic[1]:.6g}" '
                           f'offset="{j.mimic[2]:.6g}"/>')
        out.append("  </joint>")
    out.append("</robot>")
    return "\n".join(out) + "\n"


def write_urdf(spec: HandSpec, out_dir: str | Path) -> Path:
    """Write ``<out_dir>/<spec.name>.urdf`` and return its path (same spec -> same bytes)."""
    path = Path(out_dir) / f"{spec.name}.urdf"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(urdf_text(spec))
    return path


# ---------------------------------------------------------------- numpy kinematics ----
class HandKinematics:
    """Forward kinematics and fingertip Jacobians of a :class:`HandSpec`, in numpy.

    Fixed joints are folded into constant transforms at construction; each evaluation
    then runs Rodrigues' formula for all revolute joints at once and one batched 4x4
    product per tree level — a few dozen small numpy calls, which keeps F_R fast.
    """

    def __init__(self, spec: HandSpec):
        self.spec = spec
        mov = [j for j in spec.joints if j.kind == "revolute"]
        n = len(mov)
        self.n_joints = n
        # link -> (anchor, T): the link frame is W[anchor] @ T, anchor 0 = base, m + 1 = the
        # child frame of movable joint m (which does rotate with q_m).
        where = {spec.base: (0, np.eye(4))}
        self._origin = np.zeros((n, 4, 4))
        self._parent = np.zeros(n, int)
        axes = np.zeros((n, 3))
        m = 0
        for j in spec.joints:
            anchor, T = where[j.parent]
            O = np.eye(4)
            O[:3, :3], O[:3, 3] = j.rot, j.xyz
            if j.kind == "fixed":
                where[j.child] = (anchor, T @ O)
                continue
            self._origin[m], self._parent[m] = T @ O, anchor
            axes[m] = np.asarray(j.axis, float) / np.linalg.norm(j.axis)
            where[j.child] = (m + 1, np.eye(4))
            m += 1
        self._axis = axes[:, :, None]
        x, y, z = axes.T
        o = np.zeros(n)
        self._K = np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], 1)
        self._K2 = self._K @ self._K
        self._OR = self._origin[:, :3, :3].copy()
        self._ORK, self._ORK2 = self._OR @ self._K, self._OR @ self._K2
        self._local = self._origin.copy()
        self._W0 = np.zeros((n + 1, 4, 4))
        self._W0[:, 3, 3] = 1.0
        self._W0[0] = np.eye(4)
        depth = np.zeros(n + 1, int)
        for i in range(n):
            depth[i + 1] = depth[self._parent[i]] + 1
        self._levels = [np.flatnonzero(depth[1:] == d) for d in range(1, depth.max() + 1)]
        self._level_parent = [(lvl, self._parent[lvl]) for lvl in self._levels]
        self.tip_anchor = np.array([where[f"{f}_pad"][0] for f in spec.fingers])
        self._tip_T = np.array([where[f"{f}_pad"][1] for f in spec.fingers])
        self._tip_h = self._tip_T[:, :, 3:]  # homogeneous pad centre in its anchor frame
        # anc[f, m]: movable joint m lies on fingertip f's path to the base.
        self._anc = np.zeros((len(spec.fingers), n), bool)
        for f, li in enumerate(self.tip_anchor):
            while li != 0:
                self._anc[f, li - 1] = True
                li = self._parent[li - 1]
        self._anc3 = self._anc[..., None]
        self.C, self.b = spec.coupling()
        self.lower, self.upper = spec.actuator_limits()

    def joints_from_actuators(self, a: np.ndarray) -> np.ndarray:
        """Joint angles ``(..., n_joints)`` from actuator values ``(..., n_actuators)`` (rad)."""
        return np.asarray(a) @ self.C.T + self.b

    def _frames(self, q: np.ndarray) -> np.ndarray:
        """``W``: (n_joints + 1, 4, 4), base then the child frame of each movable joint."""
        s, c = np.sin(q)[:, None, None], (1.0 - np.cos(q))[:, None, None]
        local = self._local  # scratch buffer: only the rotation block changes with q
        local[:, :3, :3] = self._OR + s * self._ORK + c * self._ORK2  # O_R @ Rodrigues(q)
        W = self._W0.copy()
        for lvl, par in self._level_parent:
            W[lvl + 1] = W[par] @ local[lvl]
        return W

    def pad_frames(self, q: np.ndarray) -> np.ndarray:
        """Pad frames ``(n_fingers, 4, 4)`` in the hand base frame for joint angles ``q``."""
        return self._frames(np.asarray(q, float))[self.tip_anchor] @ self._tip_T

    def fingertips(self, q: np.ndarray) -> np.ndarray:
        """Pad-centre positions ``(n_fingers, 3)`` (m, hand base frame) for joints ``q``."""
        return (self._frames(np.asarray(q, float))[self.tip_anchor] @ self._tip_h)[:, :3, 0]

    def segments(self, q: np.ndarray) -> np.ndarray:
        """Bone segments for drawing: ``(n_joints + n_fingers, 2, 3)`` start/end points (m,
        hand base frame) - each movable joint's parent origin to its own, then each pad's
        anchor to the pad centre."""
        W = self._frames(np.asarray(q, float))
        bones = [(W[self._parent[m], :3, 3], W[m + 1, :3, 3]) for m in range(self.n_joints)]
        tips = (W[self.tip_anchor] @ self._tip_h)[:, :3, 0]
        bones += [(W[a, :3, 3], t) for a, t in zip(self.tip_anchor, tips)]
        return np.array(bones)

    def fingertips_and_jacobian(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fingertips ``(n_fingers, 3)`` and their Jacobian in actuator space
        ``(n_fingers * 3, n_actuators)`` (m/rad), chain rule through the couplings."""
        W = self._frames(self.C @ a + self.b)
        tips = (W[self.tip_anchor] @ self._tip_h)[:, :3, 0]
        Wj = W[1:]
        w = (Wj[:, :3, :3] @ self._axis)[:, :, 0]  # joint axes in the base frame
        r = tips[:, None, :] - Wj[None, :, :3, 3]  # lever arms (n_fingers, n_joints, 3)
        Jq = (w[:, [1, 2, 0]] * r[..., [2, 0, 1]] - w[:, [2, 0, 1]] * r[..., [1, 2, 0]]) * self._anc3
        return tips, Jq.transpose(0, 2, 1).reshape(-1, self.n_joints) @ self.C

    def pads_and_jacobians(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pad centres and outward pad normals (the pad frames' +z) with their Jacobians in
        actuator space: ``(tips (n_fingers, 3) m, normals (n_fingers, 3) unit, J_tip
        (n_fingers * 3, n_actuators) m/rad, J_normal (n_fingers * 3, n_actuators) 1/rad)``."""
        W = self._frames(self.C @ a + self.b)
        pads = W[self.tip_anchor] @ self._tip_T
        tips, normals = pads[:, :3, 3], pads[:, :3, 2]
        Wj = W[1:]
        w = (Wj[:, :3, :3] @ self._axis)[:, :, 0]  # joint axes in the base frame
        r = tips[:, None, :] - Wj[None, :, :3, 3]

        def cross(v: np.ndarray) -> np.ndarray:  # w_m x v_f for every (finger, joint), ancestors only
            return (w[:, [1, 2, 0]] * v[..., [2, 0, 1]] - w[:, [2, 0, 1]] * v[..., [1, 2, 0]]) * self._anc3

        Jt = cross(r).transpose(0, 2, 1).reshape(-1, self.n_joints) @ self.C
        Jn = cross(np.broadcast_to(normals[:, None, :], r.shape)).transpose(0, 2, 1).reshape(-1, self.n_joints) @ self.C
        return tips, normals, Jt, Jn


# ------------------------------------------------------------------------ physics -----
#: Constraint-solver iterations the gear couplings need to hold 0.01 rad under load.
MIN_SOLVER_ITERATIONS = 150


class SimHand:
    """A generated hand loaded in PyBullet, its couplings enforced by gear constraints.

    PyBullet ignores ``<mimic>``; each coupled joint ``q_c = k * q_d + b`` gets a
    ``JOINT_GEAR`` constraint between the driving and the coupled link. Bullet solves
    ``q_c + ratio * q_d = relativePositionTarget``, so ``ratio = -k`` and the offset ``b``
    (the fingers' -0.04545 rad, which a pure ratio cannot express) is the
    ``relativePositionTarget``. The constraint is two-way like the real linkage: a coupled
    link blocked by contact also stalls its actuator.

    Measured (tests/test_retarget_hand.py, 1 kHz): under 5 N pushed into every pad the
    couplings hold to 0.003 rad with 150 solver iterations, 0.007 with 100, but drift
    0.05 rad with 50 (the PGS solver leaves an error that grows with the load). So the
    robot scene must run ``numSolverIterations >= MIN_SOLVER_ITERATIONS``; a warning is
    raised otherwise. (Servoing each coupled joint to ``k q_d + b`` with its own motor
    was tried too: it is one-way — a blocked coupled link does not stall its actuator —
    and drifted 0.085 rad under the same load, so it is not offered.)

    Args:
        client: PyBullet client id. spec: the hand. urdf_dir: where to write its URDF.
        base_pos, base_quat: base link pose (m, xyzw). fixed_base: weld the base to the world.
        self_collision: fingers collide with each other (ancestors excluded).
        actuator_force: max motor torque (N m) of every actuator; None uses each
        actuator's URDF effort. gear_force (N m), gear_erp: gear-constraint strength.
    """

    def __init__(self, client: int, spec: HandSpec, urdf_dir: str | Path, *,
                 base_pos=(0.0, 0.0, 0.3), base_quat=(0.0, 0.0, 0.0, 1.0), fixed_base: bool = True,
                 self_collision: bool = True, actuator_force: float | None = None,
                 gear_force: float = 50.0, gear_erp: float = 0.8):
        import pybullet as p

        self._p, self.client, self.spec = p, client, spec
        its = p.getPhysicsEngineParameters(physicsClientId=client).get("numSolverIterations", 0)
        if its < MIN_SOLVER_ITERATIONS and any(j.mimic for j in spec.joints):
            warnings.warn(f"hand {spec.name}: numSolverIterations={its} < {MIN_SOLVER_ITERATIONS}; "
                          f"coupled joints may drift > 0.01 rad under load", stacklevel=2)
        jn = {j.name: j for j in spec.joints}
        self._act_force = ([float(actuator_force)] * len(spec.actuators) if actuator_force is not None
                           else [jn[a].effort for a in spec.actuators])
        flags = (p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS) if self_collision else 0
        self.body = p.loadURDF(str(write_urdf(spec, urdf_dir)), base_pos, base_quat,
                               useFixedBase=fixed_base, flags=flags, physicsClientId=client)
        self.joint_index = {p.getJointInfo(self.body, i, physicsClientId=client)[1].decode(): i
                            for i in range(p.getNumJoints(self.body, physicsClientId=client))}
        self.pad_link = {f: self.joint_index[f"{f}_pad_joint"] for f in spec.fingers}
        self._act = [self.joint_index[a] for a in spec.actuators]
        self._mov = [self.joint_index[m] for m in spec.movable]
        self.constraints: list[int] = []
        for j in (jn[m] for m in spec.movable if jn[m].mimic):
            ci, di = self.joint_index[j.name], self.joint_index[j.mimic[0]]
            # the default velocity motor would hold the coupled joint still: switch it off
            p.setJointMotorControl2(self.body, ci, p.VELOCITY_CONTROL, force=0, physicsClientId=client)
            c = p.createConstraint(self.body, ci, self.body, di, p.JOINT_GEAR, [0, 0, 1], [0, 0, 0],
                                   [0, 0, 0], physicsClientId=client)
            p.changeConstraint(c, gearRatio=-float(j.mimic[1]), relativePositionTarget=float(j.mimic[2]),
                               maxForce=gear_force, erp=gear_erp, physicsClientId=client)
            self.constraints.append(c)
        self.reset(np.clip(np.zeros(len(spec.actuators)), *spec.actuator_limits()))

    def reset(self, a: np.ndarray) -> None:
        """Teleport to actuator values ``a`` (rad), coupled joints consistent, zero velocity."""
        C, b = self.spec.coupling()
        for idx, qi in zip(self._mov, C @ np.asarray(a, float) + b):
            self._p.resetJointState(self.body, idx, float(qi), 0.0, physicsClientId=self.client)
        self.set_actuator_targets(a)

    def set_actuator_targets(self, a: np.ndarray) -> None:
        """Position-control targets for the actuators ``(n_actuators,)`` rad."""
        self._p.setJointMotorControlArray(self.body, self._act, self._p.POSITION_CONTROL,
                                          targetPositions=[float(x) for x in a],
                                          forces=self._act_force,
                                          physicsClientId=self.client)

    def set_actuator_force_limits(self, torques: np.ndarray) -> None:
        """The largest torque (N m) each actuator's drive may apply ``(n_actuators,)``:
        the position servo saturates there (a force-limited hand)."""
        t = np.asarray(torques, float)
        if t.shape != (len(self.spec.actuators),) or np.any(t < 0) or not np.all(np.isfinite(t)):
            raise ValueError(f"hand {self.spec.name}: need {len(self.spec.actuators)} finite torques >= 0, got {t}")
        self._act_force = [float(x) for x in t]

    def joint_angles(self) -> np.ndarray:
        """All movable joint angles ``(n_joints,)`` rad, spec order."""
        st = self._p.getJointStates(self.body, self._mov, physicsClientId=self.client)
        return np.array([s[0] for s in st])

    def actuators(self) -> np.ndarray:
        """Actuator joint angles ``(n_actuators,)`` rad."""
        st = self._p.getJointStates(self.body, self._act, physicsClientId=self.client)
        return np.array([s[0] for s in st])

    def coupling_error(self) -> np.ndarray:
        """``q - (C a + b)`` for every movable joint ``(n_joints,)`` rad (0 on actuators)."""
        C, b = self.spec.coupling()
        return self.joint_angles() - (C @ self.actuators() + b)

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the hand base *link* frame (PyBullet reports the base's centre of
        mass frame; this undoes the inertial offset): position (3,) m, quaternion xyzw."""
        p, c = self._p, self.client
        com_pos, com_quat = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        ipos, iquat = p.getDynamicsInfo(self.body, -1, physicsClientId=c)[3:5]
        inv_pos, inv_quat = p.invertTransform(ipos, iquat)
        pos, quat = p.multiplyTransforms(com_pos, com_quat, inv_pos, inv_quat)
        return np.array(pos), np.array(quat)

    def pad_frame(self, finger: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose of a finger's pad frame: position (3,) m, quaternion (4,) xyzw."""
        st = self._p.getLinkState(self.body, self.pad_link[finger], computeForwardKinematics=True,
                                  physicsClientId=self.client)
        return np.array(st[4]), np.array(st[5])


# ------------------------------------------------------------ spec-building helpers ----
def frame(z: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Rotation whose columns are (x, y, z) with z along ``z`` and x along ``x``'s part
    orthogonal to it (right-handed)."""
    z = np.asarray(z, float) / np.linalg.norm(z)
    x = np.asarray(x, float) - np.dot(x, z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def pad_joint(finger: str, parent: str, length: float, thickness: float) -> tuple[LinkSpec, JointSpec]:
    """The pad link of a finger whose distal segment runs along its frame's +z for
    ``length`` with its volar (palm-side) face at ``x = thickness / 2``: the pad frame sits
    ``PAD_PROUD_M`` out of that face, centred 0.55 pad-lengths from the tip, +z volar,
    +x distal; the pad box reaches ``PAD_THICKNESS_M`` inwards from it."""
    along = length - 0.55 * PAD_SIZE_M[0]
    rot = np.column_stack([[0, 0, 1], [0, -1, 0], [1, 0, 0]])  # pad x = seg z, pad z = seg x
    link = LinkSpec(f"{finger}_pad", 0.002,
                    (Shape("box", (PAD_SIZE_M[0], PAD_SIZE_M[1], PAD_THICKNESS_M),
                           (0.0, 0.0, -PAD_THICKNESS_M / 2)),), rgba=(0.2, 0.5, 0.9, 1.0))
    joint = JointSpec(f"{finger}_pad_joint", parent, link.name, (thickness / 2 + PAD_PROUD_M, 0.0, along), rot,
                      kind="fixed")
    return link, joint


def segment(name: str, length: float, width: float, thickness: float, mass: float) -> LinkSpec:
    """A finger segment link: a box from its joint along +z for ``length``."""
    return LinkSpec(name, mass, (Shape("box", (thickness, width, length), (0.0, 0.0, length / 2)),))
