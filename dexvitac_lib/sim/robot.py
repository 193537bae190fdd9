"""The robot platform in simulation: a ``pybullet_data`` arm with a generated robot hand
on its flange, the same LongLin-96 pad model on the hand's pads and a fisheye camera
below the wrist, in the same task scenes as the human rig.

- Arm: loaded with a fixed base at :data:`ARM_BASE_POSE` (on the table, behind the task
  area), its revolute joints position-controlled with torque limits (4x the URDF efforts:
  a stiff industrial servo), optionally compliant through the admittance below.
  Panda's own gripper links stay in the URDF but are hidden and never collide.
- Hand: :class:`~dexvitac_lib.bodies.handmodel.SimHand` with a free base held on the
  flange by a fixed constraint (``RobotConfig.mount_pos/quat``). Its couplings are gear
  constraints, so the world needs ``solver_iterations >= MIN_SOLVER_ITERATIONS`` (150).
  Its pads are made compliant like the human pads (contact stiffness / damping of
  ``HandParams``) and every hand link joins ``HAND_COLLISION_GROUP``, so that
  :func:`~dexvitac_lib.sim.tactile.pad_pressure` reads them exactly as on the human
  hand (its rays skip that group). Hand and arm never collide with each other.
- Camera: the fisheye (177 deg) sits below (palmar of) and behind the wrist, like the
  human rig's, its optical axis (+z) through the middle fingertip of the relaxed hand
  (:data:`AIM_CLOSURE`); +x image right (ulnar), +y image down (palmar).
- Observations follow the stream contract: ``streams.Sample`` per stream - ``tactile``
  (TactileSensorModel frames at 60 Hz from the 1 kHz physics), ``camera`` (JPEG) and
  ``pose`` (the flange in the arm base frame, as an odometry message). There is no glove
  on a robot: its proprioception is :meth:`RobotPlatform.state`.
- Actions: :class:`RobotAction` = end-effector (flange) pose in the arm base frame + the
  hand's actuators (6 for the Inspire hand); :meth:`RobotPlatform.act` solves the arm IK
  in a kinematic shadow copy of the arm, :meth:`RobotPlatform.act_joints` takes joint
  angles directly (open-loop replay of the retarget stage's ``arm_j*`` columns).
- Low-level control (:meth:`RobotPlatform.control_step`, one 1 kHz physics step; the
  environment ``sim.env.RobotEnv`` drives it):
  * the hand's force-limited position servo (:class:`HandServoConfig`): each actuator's
    drive saturates at its RH56 force threshold (``FORCE_SET`` 0..1000 units,
    :data:`NEWTONS_PER_FORCE_UNIT`), reports ``FORCE_ACT`` readings
    (:meth:`RobotPlatform.hand_force_readings`), and yields with a finger compliance
    (a 5 ms linkage lag); with per-pad force targets on a grasp (the thumb loaded), an
    FTF-style loop closes each pad towards its contact and holds its target (1 kHz);
  * the arm's Cartesian admittance (:class:`AdmittanceConfig`, 250 Hz) on a wrist F/T
    model (:meth:`RobotPlatform.contact_force`), mapped to joints by the flange Jacobian;
    a press's targets (fingers only) are its force reference, tracked along their sum's
    direction only (:meth:`RobotPlatform.press_force_ref`).
  Measured (tests/test_sim_robot_control.py): a finger closing on a rigid block stays
  within 15 % of its threshold (20 ms low-passed; the stiff servo reaches 2-3x); a press
  2.5 cm +- 1.5 cm past contact holds 1-9 N on the compliant arm, > 9 N on the stiff one.

Frames: ``world`` = the task scene (table top at z = 0); the arm base frame is
``ARM_BASE_POSE[arm]`` in it. Units m, rad, N; quaternions xyzw.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.bodies.handmodel import HandKinematics, SimHand
from dexvitac_lib.bodies.robots import RobotConfig, get_robot
from dexvitac_lib.io.streams import FINGERS, TACTILE_FRAME_HZ, FisheyeIntrinsics, Sample
from dexvitac_lib.bodies.human_hand import HAND_COLLISION_GROUP, HandParams
from dexvitac_lib.sim.tactile import TactileSensorConfig, TactileSensorModel, pad_pressure

ARM_COLLISION_GROUP = 0x80
"""Collision group of the arm's links (they collide with the scene, never with the hand)."""

ARM_BASE_POSE: dict[str, tuple[tuple[float, float, float], tuple[float, float, float, float]]] = {
    # On the table's near edge (the table spans x -0.2..0.7 m), facing +x, so the task
    # area (x 0.25-0.45 m, z 0-0.3 m) lies 0.4-0.6 m from the shoulder, inside both reaches.
    "xarm/xarm6_robot.urdf": ((-0.15, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
    "franka_panda/panda.urdf": ((-0.2, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
}

# Fisheye mount in the hand base frame, as fractions of the hand length (the human rig's
# mount: 0.30 L palmar of and 0.12 L behind the wrist).
_CAMERA_PALMAR, _CAMERA_BEHIND = 0.30, 0.12
AIM_CLOSURE = 0.25
"""Closure (fraction of each actuator's range) of the posture the camera is aimed at."""
_PANDA_GRIPPER_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


def arm_base_pose(robot: RobotConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where ``robot``'s arm base stands in the task scene: position (3,) m, quat (4,)."""
    if robot.arm_urdf not in ARM_BASE_POSE:
        raise ConfigError(f"robot {robot.name}: no base placement for arm {robot.arm_urdf!r}; "
                          f"known arms: {sorted(ARM_BASE_POSE)}")
    pos, quat = ARM_BASE_POSE[robot.arm_urdf]
    return np.array(pos), np.array(quat)


def camera_mount(kin: HandKinematics) -> tuple[np.ndarray, np.ndarray]:
    """Fisheye mount pose in the hand base frame: (pos (3,) m, quat (4,) xyzw); optical
    axis +z through the middle (else the longest) fingertip of the relaxed hand (every
    actuator at ``AIM_CLOSURE`` of its range). For the Inspire hand the middle fingertip
    then stays within 10.5 deg of the optical axis over its whole range (the issue asks
    for +-12 deg)."""
    from scipy.spatial.transform import Rotation

    spec = kin.spec
    L = spec.hand_length_m
    pos = np.array([_CAMERA_PALMAR * L, 0.0, -_CAMERA_BEHIND * L])
    tips = kin.fingertips(kin.joints_from_actuators(kin.lower + AIM_CLOSURE * (kin.upper - kin.lower)))
    target = tips[spec.fingers.index("middle")] if "middle" in spec.fingers else tips[np.argmax(tips[:, 2])]
    z = (target - pos) / np.linalg.norm(target - pos)
    x = np.array([0.0, -1.0, 0.0])  # image right = ulnar (hand base +y is radial)
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    return pos, Rotation.from_matrix(np.column_stack([x, np.cross(z, x), z])).as_quat()


# ------------------------------------------------------------ the hand's servo model ----
FORCE_SET_MAX = 1000
"""The RH56's per-actuator force threshold (register FORCE_SET, as the vendor documents
it) and its force reading (FORCE_ACT) are integers 0..1000, in the hand's own units."""
NEWTONS_PER_FORCE_UNIT: dict[str, float] = {
    # Fingertip force per FORCE unit, from the linear fits of a force-meter calibration of an
    # RH56DFX (Correll lab, rh56_controller, 2025): index 0.00748, middle 0.00645, thumb bend
    # 0.01255 N/unit (about 7 N, 6.5 N and 13 N at 1000; offsets under 0.4 N, dropped). Ring
    # and little were not measured: the index's figure; thumb rotation: the thumb bend's.
    "thumb_yaw": 0.01255, "thumb_pitch": 0.01255, "index_proximal": 0.00748, "middle_proximal": 0.00645,
    "ring_proximal": 0.00748, "little_proximal": 0.00748,
}
FINGER_ACTUATOR = {"thumb": "thumb_pitch", "index": "index_proximal", "middle": "middle_proximal",
                   "ring": "ring_proximal", "little": "little_proximal"}
"""The actuator that presses each finger's pad (thumb: its bend)."""


@dataclass(frozen=True)
class HandServoConfig:
    """The Inspire hand's force-limited position servo (see :class:`RobotPlatform`).

    Attributes:
        force_limit: cap each actuator's drive at its FORCE_SET threshold (the real
            hand's force-control setting); False = the stiff legacy servo (URDF efforts).
        force_set: threshold per actuator (ACTUATORS order) or one for all, 0..1000
            FORCE units. 400 = 3.0 N at the index, 5.0 N at the thumb (NEWTONS_PER_FORCE_UNIT):
            inside the contact bands of the four tasks (erasing 1-9 N, fruit crush >= 4.3 N),
            as an operator would set it for delicate work; the hand's own range is 0..1000.
        compliance_n_per_mm: fingertip stiffness of the servo along the pad normal, or 0 for
            none. The RH56's lead-screw linear actuators do not back-drive; what gives is the
            linkage (plastic rods, pins) and backlash. Not published: 2 N/mm is our estimate
            (a 3 N press sinks 1.5 mm, the order of the +-0.2 mm repeatability times the
            linkage's lever ratio ~5 plus play).
        compliance_lag_s: time constant of the linkage's deflection following the load, s.
            The 2 N/mm linkage against the finger's ~20 g effective mass rings at
            sqrt(k/m) ~ 300 rad/s, i.e. it settles in a few ms; 5 ms is that order and keeps
            the torque -> deflection -> torque loop's gain under 1 per 1 ms step.
        force_gain_m_per_n_s: FTF force loop (force-target actions): how fast the pad
            closes per newton of force error, m/(N s) at the pad (divided by each
            actuator's lever to rad). The stiffest load a pad meets is a rigid face: the 2 N/mm
            linkage in series with the pad's 4 x 6 kN/m contact points, ~1.8 kN/m; 0.035
            crosses over there at ~65 rad/s, where the 5 ms compliance lag costs 18 deg and
            the loop's one-step read delay ~4 deg (phase margin ~68 deg). The softest load, the
            pipette bulb's 450 N/m jaw in series with the linkage (~370 N/m), then settles with
            a ~80 ms time constant, inside its 0.6-0.9 s hold. The loop reads each pad's true
            normal force every 1 ms step: a noise-free stand-in for the board's 1 kHz samples
            (the 60 Hz frames, their bias, drift and ghosts are not in the loop). (The previous
            0.05 rad/(N s), 4 mm/(N s) at the pad, gave 0.2-0.8 s on the bulb.)
        max_close_m_s: the force loop's pad speed limit, m/s: a pad whose target is set before
            it touches closes towards the contact at most this fast (FTF closes the gripper
            until the sensed force reaches the target) - 0.5 mm per 60 Hz action period, so a
            pad a few mm short of its retargeted contact reaches it within ~0.1-0.2 s.
        max_offset_rad: bound of the loop's actuator offset (anti-windup): 0.2 rad moves a
            pad ~15 mm, more than the retargeting's fingertip error (6 mm) plus the linkage's
            deflection at a 5 N threshold (2.5 mm).
        target_min_n: a pad's force target is acted on above this (N): the retargeting's
            contact threshold on the denoised tactile (``ContactConfig.contact_n``).
    """

    force_limit: bool = True
    force_set: int | tuple[int, ...] = 400
    compliance_n_per_mm: float = 2.0
    compliance_lag_s: float = 0.005
    force_gain_m_per_n_s: float = 0.035
    max_close_m_s: float = 0.03
    max_offset_rad: float = 0.2
    target_min_n: float = 0.3

    def __post_init__(self) -> None:
        fs = np.atleast_1d(np.asarray(self.force_set))
        if np.any(fs < 0) or np.any(fs > FORCE_SET_MAX):
            raise ConfigError(f"HandServoConfig.force_set must lie in 0..{FORCE_SET_MAX}, got {self.force_set}")
        if min(self.compliance_n_per_mm, self.force_gain_m_per_n_s, self.target_min_n) < 0 or \
                min(self.compliance_lag_s, self.max_close_m_s, self.max_offset_rad) <= 0:
            raise ConfigError("HandServoConfig: compliance_n_per_mm, force_gain_m_per_n_s, target_min_n >= 0 and "
                              "compliance_lag_s, max_close_m_s, max_offset_rad > 0 required")


@dataclass(frozen=True)
class AdmittanceConfig:
    """Cartesian admittance of the arm on the hand's sensed contact force (a wrist F/T model).

    ``M x'' + D x' + K x = F - F_ref``: ``x`` is an offset (world, m) added to the
    commanded flange position, ``F`` the contact force on the hand (:meth:`RobotPlatform.contact_force`,
    a wrist F/T model) and ``F_ref`` the
    force to hold (force-target actions; 0 otherwise), updated at ``rate_hz``.

    Attributes:
        enabled: False = the stiff position-controlled arm.
        mass_kg, stiffness_n_per_m, damping_ratio: the virtual dynamics. xArm's impedance
            mode takes M in 0.02..1 kg and K in 0..2000 N/m (its user manual's
            ``set_impedance_mbk`` limits); K = 200 N/m turns a 10 mm over-press into 2 N
            instead of tens of newtons, so a +-15 mm height error (the retargeting's
            fingertip error is 10-15 mm) moves a press by +-3 N, inside erasing's 1-9 N band. M = 0.2 kg with damping ratio 2 (D = 2 zeta sqrt(K M)
            = 25 N s/m): a 5 cm/s approach onto a rigid board then peaks at ~15 N (20 ms
            low-passed), against ~35 N with M = 0.5 kg critically damped (measured with
            tests/test_sim_robot_control.py's press).
        tracking_stiffness_n_per_m: K along the force reference while a force target is held
            (a weak spring keeps the offset from drifting; the force error does the work);
            across it K stays ``stiffness_n_per_m``, so a reference the contact cannot answer
            sideways (a pad normal tilted off the board's) does not slide the hand away
            (erasing_0002 drifted 60 mm along the board with K = 20 N/m on all three axes).
        rate_hz: 250 Hz, xArm's servo cycle (RealMan's force loop is 200-1000 Hz).
        max_offset_m: the offset is bounded (a safety limit, as real force modes have).
    """

    enabled: bool = True
    mass_kg: float = 0.2
    stiffness_n_per_m: float = 200.0
    damping_ratio: float = 2.0
    tracking_stiffness_n_per_m: float = 20.0
    rate_hz: float = 250.0
    max_offset_m: float = 0.06

    def __post_init__(self) -> None:
        if not (0.02 <= self.mass_kg <= 1.0 and 0 <= self.stiffness_n_per_m <= 2000 and self.damping_ratio > 0):
            raise ConfigError("AdmittanceConfig: mass_kg in [0.02, 1], stiffness_n_per_m in [0, 2000] "
                              "(xArm's impedance limits), damping_ratio > 0 required")
        if not 50 <= self.rate_hz <= 1000 or self.max_offset_m <= 0 or self.tracking_stiffness_n_per_m < 0:
            raise ConfigError("AdmittanceConfig: rate_hz in [50, 1000], max_offset_m > 0 required")


class ArmAdmittance:
    """The admittance state (offset and its rate, world frame, m and m/s)."""

    def __init__(self, cfg: AdmittanceConfig):
        self.cfg = cfg
        self.x = np.zeros(3)
        self.v = np.zeros(3)

    def update(self, force: np.ndarray, force_ref: np.ndarray, dt: float) -> np.ndarray:
        """Integrate one control period with the sensed force on the hand ``force`` (3,) N
        and the force to hold ``force_ref`` (3,) N; returns the offset (3,) m."""
        c = self.cfg
        k = c.stiffness_n_per_m * np.eye(3)
        ref = np.asarray(force_ref, float)
        if np.any(ref):  # force-tracked along the reference only, as real force modes pick an axis
            u = ref / np.linalg.norm(ref)
            k += (c.tracking_stiffness_n_per_m - c.stiffness_n_per_m) * np.outer(u, u)
        d = 2.0 * c.damping_ratio * np.sqrt(max(c.stiffness_n_per_m, 1.0) * c.mass_kg)
        a = (np.asarray(force) - ref - d * self.v - k @ self.x) / c.mass_kg
        self.v += a * dt  # semi-implicit Euler: stable for these gains at >= 50 Hz
        self.x += self.v * dt
        n = np.linalg.norm(self.x)
        if n > c.max_offset_m:
            self.x *= c.max_offset_m / n
            self.v[:] = 0.0
        return self.x


@dataclass
class RobotAction:
    """One command: flange pose in the arm base frame (pos (3,) m, quat (4,) xyzw) and
    hand actuator targets (n_actuators,) rad."""

    ee_pos: np.ndarray
    ee_quat: np.ndarray
    hand: np.ndarray


class RobotPlatform:
    """Arm + hand + pads + wrist camera in a PyBullet world (a task scene, usually).

    Args:
        client: PyBullet client (``sim.world.connect(solver_iterations=150)``).
        robot: a name of ``retarget.robots.ROBOTS`` or a RobotConfig.
        urdf_dir: where the hand's URDF is written.
        base_pos, base_quat: arm base in the world (default :func:`arm_base_pose`).
        no_collision_with: bodies the arm must not collide with (the table it stands on).
        camera: intrinsics of the wrist fisheye, or None (no camera stream).
        tactile: the pad/board model (default realistic); rng seeds its noise.
        hand_params: pad stiffness/damping/friction shared with the human pads.
    """

    def __init__(self, client: int, robot: str | RobotConfig, urdf_dir: str | Path, *,
                 base_pos=None, base_quat=None, no_collision_with: tuple[int, ...] = (),
                 camera: FisheyeIntrinsics | None = None, tactile: TactileSensorConfig | None = None,
                 rng: np.random.Generator | None = None, hand_params: HandParams = HandParams(),
                 hand_servo: HandServoConfig | None = None, admittance: AdmittanceConfig | None = None):
        import pybullet_data

        self.client = client
        self.robot = get_robot(robot) if isinstance(robot, str) else robot
        bp, bq = arm_base_pose(self.robot)
        self.base_pos = np.asarray(bp if base_pos is None else base_pos, float)
        self.base_quat = np.asarray(bq if base_quat is None else base_quat, float)
        c = client
        self.arm = p.loadURDF(f"{pybullet_data.getDataPath()}/{self.robot.arm_urdf}", self.base_pos.tolist(),
                              self.base_quat.tolist(), useFixedBase=True, physicsClientId=c)
        info = [p.getJointInfo(self.arm, i, physicsClientId=c) for i in range(p.getNumJoints(self.arm, physicsClientId=c))]
        links = {i[12].decode(): i[0] for i in info}
        if self.robot.ee_link not in links:
            raise ConfigError(f"{self.robot.arm_urdf}: no link {self.robot.ee_link!r}")
        self.ee = links[self.robot.ee_link]
        self.joints = [i[0] for i in info if i[2] == p.JOINT_REVOLUTE]
        self.joint_names = tuple(info[j][1].decode() for j in self.joints)
        self.lower = np.array([info[j][8] for j in self.joints])
        self.upper = np.array([info[j][9] for j in self.joints])
        self._arm_force = [float(info[j][10]) * 4.0 for j in self.joints]  # URDF effort x4: a stiff servo
        for link in range(-1, len(info)):
            p.setCollisionFilterGroupMask(self.arm, link, ARM_COLLISION_GROUP, 0xFFFF & ~HAND_COLLISION_GROUP,
                                          physicsClientId=c)
            for other in no_collision_with:
                p.setCollisionFilterPair(self.arm, other, link, -1, 0, physicsClientId=c)
        for name in _PANDA_GRIPPER_LINKS:  # the hand replaces Panda's gripper
            if name in links:
                p.setCollisionFilterGroupMask(self.arm, links[name], 0, 0, physicsClientId=c)
                p.changeVisualShape(self.arm, links[name], rgbaColor=[0, 0, 0, 0], physicsClientId=c)
        for j in [i[0] for i in info if i[2] == p.JOINT_PRISMATIC]:
            p.setJointMotorControl2(self.arm, j, p.POSITION_CONTROL, targetPosition=0.0, force=20.0, physicsClientId=c)

        # hand on the flange
        self.spec = self.robot.hand()
        self.kin = HandKinematics(self.spec)
        hp, hq = self._hand_pose_from_flange(*self.flange_pose_world())
        self.hand = SimHand(c, self.spec, urdf_dir, base_pos=hp, base_quat=hq, fixed_base=False)
        for link in range(-1, p.getNumJoints(self.hand.body, physicsClientId=c)):
            p.setCollisionFilterGroupMask(self.hand.body, link, HAND_COLLISION_GROUP, 0xFFFF & ~ARM_COLLISION_GROUP,
                                          physicsClientId=c)
            p.changeDynamics(self.hand.body, link, lateralFriction=hand_params.friction, physicsClientId=c)
        for link in self.hand.pad_link.values():
            p.changeDynamics(self.hand.body, link, contactStiffness=hand_params.pad_stiffness,
                             contactDamping=hand_params.pad_damping, physicsClientId=c)
        ipos, iquat = p.getDynamicsInfo(self.arm, self.ee, physicsClientId=c)[3:5]
        parent = p.multiplyTransforms(*p.invertTransform(ipos, iquat), self.robot.mount_pos, self.robot.mount_quat)
        hpos, hquat = p.getDynamicsInfo(self.hand.body, -1, physicsClientId=c)[3:5]
        child = p.invertTransform(hpos, hquat)
        self.mount_constraint = p.createConstraint(
            self.arm, self.ee, self.hand.body, -1, p.JOINT_FIXED, [0, 0, 0], parentFramePosition=parent[0],
            childFramePosition=child[0], parentFrameOrientation=parent[1], childFrameOrientation=child[1],
            physicsClientId=c)
        p.changeConstraint(self.mount_constraint, maxForce=5000.0, physicsClientId=c)

        self.camera_mount = camera_mount(self.kin)
        self.intrinsics = camera
        self._camera = None
        if camera is not None:
            from dexvitac_lib.sim.fisheye import FisheyeCamera

            self._camera = FisheyeCamera(camera)
            self._camera.cull_meshes_of(c, self.arm)  # the arm's detailed meshes, mostly out of view
        self.board = TactileSensorModel(tactile or TactileSensorConfig(), rng or np.random.default_rng(0))
        self._ik = None
        self.t_ns = 0
        self._dt_ns = int(round(1e9 * p.getPhysicsEngineParameters(physicsClientId=c)["fixedTimeStep"]))
        self._frame_period_ns = int(round(1e9 / TACTILE_FRAME_HZ))
        self._next_frame_ns = self._frame_period_ns
        self.last_frame = None
        self.true_force = np.zeros((len(FINGERS),) + self.board.bias_counts.shape[1:])
        self._setup_controllers(hand_servo, admittance)
        self.reset(np.clip(np.zeros(len(self.joints)), self.lower, self.upper), self.kin.lower)

    # ------------------------------------------------------------------ frames
    def _hand_pose_from_flange(self, pos, quat) -> tuple[tuple, tuple]:
        return p.multiplyTransforms(list(pos), list(quat), self.robot.mount_pos, self.robot.mount_quat)

    def flange_pose_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The flange (``ee_link``) frame in the world: pos (3,), quat (4,)."""
        st = p.getLinkState(self.arm, self.ee, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(st[4]), np.array(st[5])

    def to_base(self, pos, quat) -> tuple[np.ndarray, np.ndarray]:
        """A world pose in the arm base frame."""
        inv = p.invertTransform(self.base_pos.tolist(), self.base_quat.tolist())
        bp, bq = p.multiplyTransforms(*inv, list(pos), list(quat))
        return np.array(bp), np.array(bq)

    def to_world(self, pos, quat) -> tuple[np.ndarray, np.ndarray]:
        """An arm-base-frame pose in the world."""
        wp, wq = p.multiplyTransforms(self.base_pos.tolist(), self.base_quat.tolist(), list(pos), list(quat))
        return np.array(wp), np.array(wq)

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The flange in the arm base frame: pos (3,) m, quat (4,) xyzw."""
        return self.to_base(*self.flange_pose_world())

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the wrist fisheye (+z optical axis, +x image right, +y down),
        from the hand base link's actual pose."""
        bp, bq = self.hand.base_pose()
        wp, wq = p.multiplyTransforms(bp.tolist(), bq.tolist(), self.camera_mount[0].tolist(),
                                      self.camera_mount[1].tolist())
        return np.array(wp), np.array(wq)

    # ------------------------------------------------------------------ control
    def reset(self, q_arm: np.ndarray, hand: np.ndarray) -> None:
        """Teleport the arm to ``q_arm`` (dof,) rad and the hand to actuators ``hand``
        (scene set-up only), holding them there; the low-level controllers start afresh."""
        q_arm = np.clip(np.asarray(q_arm, float), self.lower, self.upper)
        for j, v in zip(self.joints, q_arm):
            p.resetJointState(self.arm, j, float(v), 0.0, physicsClientId=self.client)
        hp, hq = self._hand_pose_from_flange(*self.flange_pose_world())
        ipos, iquat = p.getDynamicsInfo(self.hand.body, -1, physicsClientId=self.client)[3:5]
        com = p.multiplyTransforms(hp, hq, ipos, iquat)
        p.resetBasePositionAndOrientation(self.hand.body, com[0], com[1], physicsClientId=self.client)
        p.resetBaseVelocity(self.hand.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.hand.reset(np.clip(np.asarray(hand, float), self.kin.lower, self.kin.upper))
        self._force_offset[:] = 0.0
        self._comp_offset[:] = 0.0
        self._arm_offset_q[:] = 0.0
        if self.admittance is not None:
            self.admittance = ArmAdmittance(self.admittance.cfg)
        self.act_joints(q_arm, hand)

    def act_joints(self, q_arm: np.ndarray, hand: np.ndarray) -> None:
        """Arm joint targets (dof,) rad and hand actuator targets (n_actuators,) rad."""
        q_arm = np.clip(np.asarray(q_arm, float), self.lower, self.upper)
        p.setJointMotorControlArray(self.arm, self.joints, p.POSITION_CONTROL, targetPositions=q_arm.tolist(),
                                    forces=self._arm_force, physicsClientId=self.client)
        self.hand.set_actuator_targets(np.clip(np.asarray(hand, float), self.kin.lower, self.kin.upper))

    # ------------------------------------------------------------------ low-level control
    def _setup_controllers(self, hand_servo: HandServoConfig | None, admittance: AdmittanceConfig | None) -> None:
        c = self.client
        self.servo = hand_servo
        self.admittance = ArmAdmittance(admittance) if admittance is not None and admittance.enabled else None
        acts = self.spec.actuators
        self._act_joint = [self.hand.joint_index[a] for a in acts]
        # lever of each actuator to its pad (finger actuators) at the camera's aim posture
        a_mid = self.kin.lower + AIM_CLOSURE * (self.kin.upper - self.kin.lower)
        self.hand.reset(a_mid)
        self.lever_m = np.full(len(acts), 0.08)
        for f, a in FINGER_ACTUATOR.items():
            if a in acts and f in self.hand.pad_link:
                j = self.hand.joint_index[a]
                axis_pos = np.array(p.getLinkState(self.hand.body, j, computeForwardKinematics=True,
                                                   physicsClientId=c)[4])
                self.lever_m[acts.index(a)] = float(np.linalg.norm(self.hand.pad_frame(f)[0] - axis_pos))
        self.n_per_unit = np.array([NEWTONS_PER_FORCE_UNIT.get(a, 0.0075) for a in acts])
        if hand_servo is not None and hand_servo.force_limit:
            fs = np.broadcast_to(np.asarray(hand_servo.force_set, float), (len(acts),))
            self.force_set = fs.copy()
            self.hand.set_actuator_force_limits(fs * self.n_per_unit * self.lever_m)  # saturates at the threshold
        else:
            self.force_set = None
        self._finger_act = {f: acts.index(a) for f, a in FINGER_ACTUATOR.items()
                            if a in acts and f in self.hand.pad_link}
        self._force_offset = np.zeros(len(acts))
        self._comp_offset = np.zeros(len(acts))
        self._arm_offset_q = np.zeros(len(self.joints))
        self._ctrl_k = 0
        self._adm_every = (max(1, int(round(1.0 / (admittance.rate_hz * self._dt_ns * 1e-9))))
                           if self.admittance is not None else 0)
        movable = [i for i in range(p.getNumJoints(self.arm, physicsClientId=c))
                   if p.getJointInfo(self.arm, i, physicsClientId=c)[2] != p.JOINT_FIXED]
        self._jac_cols = [movable.index(j) for j in self.joints]
        self._movable = movable

    def actuator_torques(self) -> np.ndarray:
        """(n_actuators,) N m the hand's drives apply this step."""
        st = p.getJointStates(self.hand.body, self._act_joint, physicsClientId=self.client)
        return np.array([s[3] for s in st])

    def hand_force_readings(self) -> np.ndarray:
        """(n_actuators,) the hand's force readings as the real one reports them (FORCE_ACT,
        0..1000 FORCE units): the drive's load as a force at its pad."""
        n = np.abs(self.actuator_torques()) / self.lever_m
        return np.clip(np.rint(n / self.n_per_unit), 0, FORCE_SET_MAX).astype(np.int32)

    def contact_force(self) -> np.ndarray:
        """(3,) N, world: the wrist force/torque sensor's force - every contact's normal
        force on the hand's links (pads or bare links; friction left out), as a 6-axis
        sensor between flange and hand (xArm's optional F/T sensor) measures it."""
        out = np.zeros(3)
        for c in p.getContactPoints(bodyA=self.hand.body, physicsClientId=self.client):
            if c[9] > 0:
                out += c[9] * np.asarray(c[7])  # normal on B, pointing from B to A (the hand)
        return out

    def pad_normals(self) -> np.ndarray:
        """(5, 3) world unit normals (+z, outward) of the pads, FINGERS order (0 if absent)."""
        out = np.zeros((len(FINGERS), 3))
        for i, f in enumerate(FINGERS):
            if f in self.hand.pad_link:
                out[i] = np.array(p.getMatrixFromQuaternion(self.hand.pad_frame(f)[1].tolist())).reshape(3, 3)[:, 2]
        return out

    def press_force_ref(self, force_target: np.ndarray) -> np.ndarray:
        """(3,) N, world: the force the arm's admittance holds for per-pad targets (5,) N.

        A press (only fingers loaded, e.g. erasing's board) pushes the world with the sum of
        its pads' forces along their normals; the hand feels the reverse. A grasp (the thumb
        loaded, :meth:`is_grasp`) squeezes with internal forces that cancel on the object
        (the human's pads faced each other), so the arm holds 0 and the hand's force loop
        holds the squeeze. Summing a grasp's targets along this hand's pad normals (its thumb
        pad faces the index only to within ~82 deg, ``bodies.pinch.pinch_feasibility``) gave a
        net force of the order of the grip that no fixed or held object answers: pipetting_0000's
        arm rose to its 60 mm offset limit within 1.5 s and left the bulb."""
        if self.is_grasp(force_target):
            return np.zeros(3)
        on = np.asarray(force_target, float) > self._target_min_n
        return -(np.where(on, force_target, 0.0)[:, None] * self.pad_normals()).sum(axis=0)

    @property
    def _target_min_n(self) -> float:
        return self.servo.target_min_n if self.servo is not None else 0.0

    def is_grasp(self, force_target: np.ndarray) -> bool:
        """Whether per-pad targets (5,) N load the thumb (a grasp, or the onset of one: the
        thumb opposes the fingers; the hand's force loop holds it) rather than fingers alone
        (a press: the arm's admittance holds it; the fingers keep their position command, so
        two loops never fight over one force)."""
        return bool(np.asarray(force_target, float)[0] > self._target_min_n)  # FINGERS order: thumb first

    def _arm_jacobian(self) -> np.ndarray:
        q_all = [s[0] for s in p.getJointStates(self.arm, self._movable, physicsClientId=self.client)]
        z = [0.0] * len(q_all)
        jl, _ = p.calculateJacobian(self.arm, self.ee, [0.0, 0.0, 0.0], q_all, z, z, physicsClientId=self.client)
        return np.asarray(jl)[:, self._jac_cols]

    def control_step(self, q_arm: np.ndarray, hand: np.ndarray, force_target: np.ndarray | None = None) -> None:
        """One physics step under the low-level controllers (1 kHz), then :meth:`step`.

        Args:
            q_arm: (dof,) arm joint targets, rad (the position command).
            hand: (n_actuators,) hand actuator targets, rad.
            force_target: (5,) N per pad (FINGERS order) to hold on contact, NaN or <= 0 =
                none (force-target actions), or None.
        Arm: with admittance, every 1/rate_hz the offset is integrated from
        :meth:`contact_force` (the reference: :meth:`press_force_ref`) and mapped to joints
        through the flange Jacobian (damped least squares). Hand: the servo's compliance
        moves each target back by its (5 ms-lagged) load over the stiffness; on a grasp
        (:meth:`is_grasp`) each pad with a target is closed at a rate proportional to its
        force error, touching or not, until it holds that force (every step: 1 kHz).
        """
        hand = np.asarray(hand, float).copy()
        tgt = None if force_target is None else np.nan_to_num(np.asarray(force_target, float), nan=0.0)
        if self.admittance is not None and self._ctrl_k % self._adm_every == 0:
            f_ref = np.zeros(3) if tgt is None else self.press_force_ref(tgt)
            dx = self.admittance.update(self.contact_force(), f_ref, self._adm_every * self._dt_ns * 1e-9)
            J = self._arm_jacobian()
            self._arm_offset_q = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), dx)
        self._ctrl_k += 1
        s = self.servo
        if s is not None:
            dt = self._dt_ns * 1e-9
            touch = self.touch()
            grasp = tgt is not None and self.is_grasp(tgt)
            for f, i in self._finger_act.items():
                fi = FINGERS.index(f)
                if tgt is not None and tgt[fi] > s.target_min_n and grasp:
                    # FTF: close (or open) the pad at a rate proportional to the error of its
                    # force (the pad's true normal force, see force_gain_m_per_n_s), towards
                    # the contact if it does not touch yet, at most max_close_m_s; the force
                    # limit still caps the drive's whole load
                    v = np.clip(s.force_gain_m_per_n_s * (tgt[fi] - touch[fi]), -s.max_close_m_s, s.max_close_m_s)
                    self._force_offset[i] = np.clip(self._force_offset[i] + v / self.lever_m[i] * dt,
                                                    -s.max_offset_rad, s.max_offset_rad)
                else:  # no target: back to the position command (~50 ms)
                    self._force_offset[i] *= 0.98
            hand = hand + self._force_offset
            if s.compliance_n_per_mm > 0:
                # the linkage's deflection follows the drive's load through a first-order lag:
                # fed back unfiltered (one step late, through PyBullet's stiff position servo)
                # the loop gain at 1 kHz exceeds 1 and the drive chattered between +- its
                # limit in free air (FORCE_ACT read 400 with nothing touched)
                k_rad = s.compliance_n_per_mm * 1e3 * self.lever_m**2  # N m / rad at the drive
                alpha = min(1.0, dt / s.compliance_lag_s)
                self._comp_offset += alpha * (self.actuator_torques() / k_rad - self._comp_offset)
                hand = hand - self._comp_offset
        self.act_joints(np.asarray(q_arm, float) + self._arm_offset_q, hand)
        self.step()

    def solve_ik(self, ee_pos: np.ndarray, ee_quat: np.ndarray, q0: np.ndarray | None = None):
        """Arm joints (dof,) rad for a flange pose in the arm base frame (pos (3,) m, quat
        (4,) xyzw), solved in a kinematic shadow arm warm-started from ``q0`` (default: the
        current joints). Returns the ``retarget.arm.ArmIKResult`` of that one target."""
        if self._ik is None:
            from dexvitac_lib.bodies.arm_ik import ArmIK

            self._ik_client = p.connect(p.DIRECT)
            self._ik = ArmIK(self._ik_client, self.robot.arm_urdf, self.robot.ee_link)
        return self._ik.solve(np.asarray(ee_pos, float)[None], np.asarray(ee_quat, float)[None],
                              q0=self.arm_angles() if q0 is None else q0)

    def act(self, action: RobotAction) -> np.ndarray:
        """Move towards an end-effector pose (arm base frame) and hand actuators (IK, see
        :meth:`solve_ik`). Returns the joint targets (dof,) rad."""
        q = self.solve_ik(action.ee_pos, action.ee_quat).q[0]
        self.act_joints(q, action.hand)
        return q

    def close(self) -> None:
        """Release the IK shadow client (the world client is the caller's)."""
        if self._ik is not None and p.isConnected(self._ik_client):
            p.disconnect(self._ik_client)
        self._ik = None

    def arm_angles(self) -> np.ndarray:
        """(dof,) arm joint angles, rad."""
        return np.array([s[0] for s in p.getJointStates(self.arm, self.joints, physicsClientId=self.client)])

    def state(self) -> dict[str, np.ndarray]:
        """Proprioception: arm joint angles, hand actuator angles (rad), flange pose."""
        pos, quat = self.ee_pose()
        return {"arm_q": self.arm_angles(), "hand_a": self.hand.actuators(), "ee_pos": pos, "ee_quat": quat}

    # ------------------------------------------------------------------ sensing
    def pad_forces(self) -> np.ndarray:
        """(5, 8, 16) true force per taxel, N, ``streams.FINGERS`` order (zeros for a
        finger the hand lacks)."""
        out = np.zeros_like(self.true_force)
        for i, f in enumerate(FINGERS):
            if f in self.hand.pad_link:
                out[i] = pad_pressure(self.client, self.hand.body, self.hand.pad_link[f])
        return out

    def step(self) -> None:
        """One physics step, then the tactile board samples the pads (1 kHz); a 60 Hz
        frame is completed when due (``last_frame``)."""
        p.stepSimulation(physicsClientId=self.client)
        self.t_ns += self._dt_ns
        self.true_force = self.pad_forces()
        self.board.sample(self.true_force, self.t_ns)
        if self.t_ns >= self._next_frame_ns:
            self.last_frame = self.board.frame(device_ns=self.t_ns)
            self._next_frame_ns += self._frame_period_ns

    def touch(self) -> np.ndarray:
        """(5,) N true normal force per pad this step."""
        return self.true_force.sum(axis=(1, 2))

    def observe(self, host_ns: int | None = None) -> dict[str, Sample]:
        """The observation in the stream contract: ``{"tactile", "pose"[, "camera"]}`` ->
        ``streams.Sample`` stamped ``host_ns`` (default: the platform's sim time)."""
        import cv2

        t = self.t_ns if host_ns is None else int(host_ns)
        out = {}
        fr = self.last_frame
        if fr is not None:
            out["tactile"] = Sample("tactile", t, int(fr.device_ns), {
                "raw": fr.raw, "force": fr.force, "seq": np.uint32(fr.seq), "n_samples": np.uint16(fr.n_samples)})
        pos, quat = self.ee_pose()
        lin, ang = p.getLinkState(self.arm, self.ee, computeLinkVelocity=True, physicsClientId=self.client)[6:8]
        R = np.array(p.getMatrixFromQuaternion(self.base_quat.tolist())).reshape(3, 3)
        out["pose"] = Sample("pose", t, None, {"position": pos, "orientation": quat,
                                               "linear_velocity": R.T @ np.array(lin),
                                               "angular_velocity": R.T @ np.array(ang), "confidence": np.uint8(3)})
        if self._camera is not None:
            rgb = self._camera.render(self.client, *self.camera_pose())
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            out["camera"] = Sample("camera", t, None, {"jpeg": buf.tobytes()})
        return out

