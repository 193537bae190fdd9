"""What every simulated task shares: the Task API, the hand command, operator styles,
scene primitives, the grasp model, and the demonstrator's building blocks (pinch
postures of the hand, squeeze by feel, tremor).

A task is one episode of one of the paper's four tasks. It samples hidden physical
parameters from its rng at construction (``.hidden``, JSON-able), builds its scene into a
PyBullet client, plays a scripted human demonstrator (``.command``) that may react to
touch, accumulates its success statistics every physics step (``.on_step``) and finally
judges the episode from physical state only (``.outcome``).

Blind demonstrators (``Task(rng, blind=True)``): the same script, but what it feels is
replaced by what its model of the scene predicts (:meth:`Task.predicted_touch`): the
quantities the camera shows, with the error of a camera estimate at the policy
resolution (``CAMERA_*_ERROR``), and the prior means of those it cannot show
(``Task.invisible``). See :mod:`.necessity`.

Scenes as data: :meth:`Task.scene` / :meth:`Task.from_scene` carry an episode's scene
(placements, hidden parameters, operator, the demonstrator's generators) without seeds;
the rig writes it into ``sim_episode.json`` (``rig.rebuild_scene``).

Units: metres, seconds, newtons, radians; quaternions xyzw; world z up, table top at z=0.
"""
from __future__ import annotations

import bisect
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Sequence

import numpy as np
import pybullet as p

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import N_FINGERS

TABLE_TOP_Z = 0.0
"""World height of the table top (m)."""
FORCE_FILTER_TAU_S = 0.02
"""Success checks judge contact forces low-passed over ~20 ms: a rigid-body solver's
single-step force spikes are not something a bulb, a board or a fruit responds to."""
POLICY_CAMERA_PX = 96
"""Image size (px across) a policy sees; what a blind demonstrator may know from the
camera is stated at this resolution."""
CAMERA_PIXEL_RAD = math.radians(177.0) / POLICY_CAMERA_PX
"""Angle one pixel subtends at the policy resolution (177 deg fisheye, equidistant):
1.84 deg = 32 mrad."""
CAMERA_POSITION_ERROR_M = 0.5 * CAMERA_PIXEL_RAD * 0.3
"""sd of a camera estimate of where an object is (m): half a pixel (a centroid or edge
located to about half a pixel) at the 0.3 m from lens to the work area: 4.8 mm."""
CAMERA_SIZE_ERROR_M = 0.5 * CAMERA_PIXEL_RAD * 0.15
"""sd of a camera estimate of an object's width (m) from the hand's close view (0.15 m,
both edges at the same depth, half a pixel): 2.4 mm."""
CAMERA_TILT_ERROR_RAD = math.atan2(CAMERA_POSITION_ERROR_M, 0.15)
"""sd of a camera estimate of a surface's tilt (rad): the position error across a
15 cm wide board: 1.8 deg."""


# --------------------------------------------------------------------------- commands
@dataclass
class HandCommand:
    """What the demonstrator asks of the hand at one instant.

    Attributes:
        wrist_pos: (3,) wrist position, world frame (m).
        wrist_quat: (4,) wrist orientation, xyzw.
        joints: (20,) joint targets, rad, in ``HUMAN_JOINTS`` order.
    """

    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    joints: np.ndarray


@dataclass(frozen=True)
class Operator:
    """A demonstrator's style (one per recorded person).

    Attributes:
        name: label written to the session.
        speed: > 1 moves faster than nominal (durations are divided by it).
        aperture: extra hand opening before a grasp, fraction of the nominal (0.2 = 20 %).
        force_scale: how hard this person tends to press/grip, x the nominal target.
        force_noise: relative error of the person's force target per episode (sd).
        tremor_m: wrist tremor amplitude (m, sd of a slow random wobble).
        aim_error_m: sd of the person's error placing the hand over a seen target (m).
    """

    name: str = "average"
    speed: float = 1.0
    aperture: float = 0.2
    force_scale: float = 1.0
    force_noise: float = 0.08
    tremor_m: float = 0.0008
    aim_error_m: float = 0.003

    def __post_init__(self) -> None:
        if not 0.3 <= self.speed <= 3.0:
            raise ConfigError(f"Operator {self.name!r}: speed {self.speed} outside [0.3, 3]")
        if not 0.0 <= self.aperture <= 1.0:
            raise ConfigError(f"Operator {self.name!r}: aperture {self.aperture} outside [0, 1]")
        if not 0.3 <= self.force_scale <= 3.0:
            raise ConfigError(f"Operator {self.name!r}: force_scale {self.force_scale} outside [0.3, 3]")
        if self.force_noise < 0 or self.tremor_m < 0 or self.aim_error_m < 0:
            raise ConfigError(f"Operator {self.name!r}: noise levels must be >= 0")


OPERATORS: dict[str, Operator] = {
    "careful": Operator("careful", speed=0.85, aperture=0.3, force_scale=0.92, force_noise=0.06,
                        tremor_m=0.0005, aim_error_m=0.002),
    "average": Operator("average"),
    "brisk": Operator("brisk", speed=1.2, aperture=0.12, force_scale=1.08, force_noise=0.1,
                      tremor_m=0.0012, aim_error_m=0.004),
}


def sample_operator(rng: np.random.Generator) -> Operator:
    """One of ``OPERATORS``, chosen by the rng (the person recording this episode)."""
    names = sorted(OPERATORS)
    return OPERATORS[names[int(rng.integers(len(names)))]]


def resolve_operator(operator: Operator | str | None, rng: np.random.Generator) -> Operator:
    """An Operator from an Operator, a name in ``OPERATORS`` or None (sampled)."""
    if operator is None:
        return sample_operator(rng)
    if isinstance(operator, Operator):
        return operator
    if operator not in OPERATORS:
        raise ConfigError(f"unknown operator {operator!r}; known: {sorted(OPERATORS)}")
    return OPERATORS[operator]


# --------------------------------------------------------------------------- the Task API
class Task(ABC):
    """One episode of a task: hidden parameters, scene, demonstrator, success check.

    Args:
        rng: the episode's generator; it alone decides the hidden parameters, the object
            poses and the demonstrator's variability (same seed -> same episode).
        operator: an Operator, a name in ``OPERATORS`` or None (drawn from the rng).
        nominal_duration_s: scripted demo length at speed 1 (default: the class's,
            taken from the paper's Fig. 7); the script's phases scale with it.
    """

    name: ClassVar[str] = ""
    default_duration_s: ClassVar[float] = 10.0

    #: hidden quantities the camera cannot see, name -> (low, high) of their draw: the
    #: blind demonstrator assumes the mean; the touch-necessity benchmark renders the extremes
    invisible: ClassVar[dict[str, tuple[float, float]]] = {}
    #: hidden quantities the camera does see, to its precision (the ``CAMERA_*_ERROR`` sds)
    seen: ClassVar[dict[str, tuple[float, float]]] = {}

    def __init__(self, rng: np.random.Generator, *, operator: Operator | str | None = None,
                 nominal_duration_s: float | None = None, blind: bool = False):
        self.rng = rng
        self.blind = bool(blind)
        # what a blind demonstrator's camera estimates get wrong: its own generator (a
        # child of the episode's seed), so a blind episode has the same scene and
        # demonstrator draws as the touch one
        seq = getattr(rng.bit_generator, "seed_seq", None)
        self.vision_rng = np.random.default_rng(seq.spawn(1)[0] if seq is not None else 0)
        self._vision_rng_state = self.vision_rng.bit_generator.state
        self.operator = resolve_operator(operator, rng)
        self.nominal_duration_s = float(nominal_duration_s or self.default_duration_s)
        if not 1.0 <= self.nominal_duration_s <= 120.0:
            raise ConfigError(f"{self.name}: nominal_duration_s {self.nominal_duration_s} outside [1, 120] s")
        self.duration_s = self.nominal_duration_s / self.operator.speed
        self.hidden: dict[str, Any] = {}
        self.client: int | None = None
        self.hand = None
        self.table: int | None = None

    # -- the scene as data
    #: the attributes drawn in __init__ that build_scene places objects by
    scene_attributes: ClassVar[tuple[str, ...]] = ()

    def scene_options(self) -> dict[str, Any]:
        """Constructor options beyond the common ones (e.g. the number of fruits)."""
        return {}

    def scene(self) -> dict[str, Any]:
        """Everything :meth:`from_scene` needs to rebuild this episode's scene without
        drawing a random number: task, operator style, durations, options, hidden
        parameters and object placements (JSON-able)."""
        from dataclasses import asdict

        def plain(v):
            return v.tolist() if isinstance(v, np.ndarray) else v

        return {"task": self.name, "operator_style": asdict(self.operator),
                "nominal_duration_s": self.nominal_duration_s, "options": self.scene_options(),
                "hidden": {k: plain(v) for k, v in self.hidden.items()},
                "objects": {k: plain(getattr(self, k)) for k in self.scene_attributes},
                # the demonstrator's generators as they stood before it planned: the same
                # person's same motions (with the same physics) in a rebuilt scene
                "demonstrator_rng": getattr(self, "_plan_rng_state", self.rng.bit_generator.state),
                "vision_rng": self._vision_rng_state}

    @staticmethod
    def from_scene(scene: dict[str, Any], *, blind: bool = False) -> "Task":
        """The task of a :meth:`scene` dict (e.g. ``sim_episode.json``'s ``scene``): the
        same hidden parameters and object placements, not re-drawn. The demonstrator's
        own draws (made in :meth:`plan`) are not part of a scene.

        Raises:
            ConfigError: unknown task, or a scene that lacks a key.
        """
        TASKS = {c.name: c for c in _subclasses(Task) if c.name}  # every task class (the package imports them all)

        missing = [k for k in ("task", "operator_style", "nominal_duration_s", "options", "hidden", "objects")
                   if k not in scene]
        if missing:
            raise ConfigError(f"scene lacks {missing}")
        cls = TASKS.get(scene["task"])
        if cls is None:
            raise ConfigError(f"scene of unknown task {scene['task']!r}; known: {sorted(TASKS)}")
        absent = [k for k in cls.scene_attributes if k not in scene["objects"]]
        if absent:
            raise ConfigError(f"{scene['task']} scene lacks the object placements {absent}")
        task = cls(np.random.default_rng(0), operator=Operator(**scene["operator_style"]),
                   nominal_duration_s=scene["nominal_duration_s"], blind=blind, **scene["options"])
        task.hidden = {k: (list(v) if isinstance(v, list) else v) for k, v in scene["hidden"].items()}
        for k in cls.scene_attributes:
            v = scene["objects"][k]
            setattr(task, k, np.asarray(v, float) if isinstance(v, list) else v)
        for attr, key in (("rng", "demonstrator_rng"), ("vision_rng", "vision_rng")):
            if scene.get(key):
                g = np.random.default_rng(0)
                g.bit_generator.state = scene[key]
                setattr(task, attr, g)
        task._vision_rng_state = task.vision_rng.bit_generator.state
        return task

    # -- scene
    def build(self, client: int, hand=None) -> None:
        """Load the scene into ``client``; with a hand, also plan the demonstrator."""
        self.client = client
        self.table = make_table(client)
        self.build_scene(client)
        self.hand = hand
        if hand is not None:
            self._plan_rng_state = self.rng.bit_generator.state
            self.plan(hand)

    @abstractmethod
    def build_scene(self, client: int) -> None:
        """Create the task's objects (the table exists already as ``self.table``)."""

    def plan(self, hand) -> None:
        """Prepare the scripted demonstrator for ``hand`` (called by build)."""
        raise NotImplementedError(f"{self.name}: no demonstrator")

    # -- demonstrator
    @abstractmethod
    def command(self, t_s: float, hand, touch: np.ndarray) -> HandCommand:
        """The scripted human's command at time ``t_s`` given the felt per-finger normal
        forces ``touch`` ((5,) N, thumb..little). A blind task ignores ``touch`` and goes
        by :meth:`predicted_touch` instead (see :meth:`sense`)."""

    def sense(self, hand, touch: np.ndarray) -> np.ndarray:
        """What the demonstrator goes by: the felt forces, or (``blind``) the forces its
        model of the scene predicts from what the camera shows and the prior means of
        what it cannot show."""
        return self.predicted_touch(hand) if self.blind else np.asarray(touch, float)

    def predicted_touch(self, hand) -> np.ndarray:
        """(5,) N: the per-finger forces a blind demonstrator expects for the hand's
        current pose (the task's model at the prior mean of its invisible quantities)."""
        raise NotImplementedError(f"{self.name}: no blind model")

    # -- success statistics
    @abstractmethod
    def on_step(self, client: int, t_s: float) -> None:
        """Update the success statistics after a physics step (keep it cheap)."""

    def done(self, t_s: float) -> bool:
        """True when the demonstration is over."""
        return t_s >= self.duration_s

    @abstractmethod
    def outcome(self) -> tuple[bool, str]:
        """(success, reason in plain words), judged from the physical state seen."""


# --------------------------------------------------------------------------- scene
def make_table(client: int, half_extents=(0.45, 0.45, 0.02), rgba=(0.55, 0.42, 0.3, 1.0)) -> int:
    """A static table whose top is at ``TABLE_TOP_Z``; returns its body id."""
    return make_box(client, half_extents, (0.25, 0.0, TABLE_TOP_Z - half_extents[2]), rgba=rgba,
                    mass=0.0, friction=0.8)


def make_box(client: int, half_extents, pos, quat=(0, 0, 0, 1), *, rgba=(0.8, 0.8, 0.8, 1.0),
             mass: float = 0.0, friction: float = 0.8, collide: bool = True) -> int:
    """A box body (static if mass 0). Returns its body id."""
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=client) if collide else -1
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=list(rgba),
                              physicsClientId=client)
    body = p.createMultiBody(mass, col, vis, list(pos), list(quat), physicsClientId=client)
    if collide:
        p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=client)
    return body


def make_compound(client: int, boxes: Sequence[tuple], pos, quat=(0, 0, 0, 1), *, rgba=(0.8, 0.8, 0.8, 1.0),
                  friction: float = 0.8) -> int:
    """A static body made of boxes ``[(half_extents, local_pos[, local_quat]), ...]`` (a
    holder, a basket)."""
    he = [list(b[0]) for b in boxes]
    lp = [list(b[1]) for b in boxes]
    lq = [list(b[2]) if len(b) > 2 else [0, 0, 0, 1] for b in boxes]
    col = p.createCollisionShapeArray([p.GEOM_BOX] * len(boxes), halfExtents=he, collisionFramePositions=lp,
                                      collisionFrameOrientations=lq, physicsClientId=client)
    vis = p.createVisualShapeArray([p.GEOM_BOX] * len(boxes), halfExtents=he, visualFramePositions=lp,
                                   visualFrameOrientations=lq, rgbaColors=[list(rgba)] * len(boxes),
                                   physicsClientId=client)
    body = p.createMultiBody(0.0, col, vis, list(pos), list(quat), physicsClientId=client)
    p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=client)
    return body


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return np.asarray(p.getQuaternionFromEuler([roll, pitch, yaw]), dtype=float)


def quat_to_matrix(q) -> np.ndarray:
    return np.asarray(p.getMatrixFromQuaternion(list(q)), dtype=float).reshape(3, 3)


# --------------------------------------------------------------------------- contacts
class LowPass:
    """First-order low-pass filter, y += (x - y) dt / tau."""

    def __init__(self, tau_s: float = FORCE_FILTER_TAU_S, dt_s: float = 1e-3):
        self.alpha = min(1.0, dt_s / tau_s)
        self.y = 0.0

    def __call__(self, x: float) -> float:
        self.y += self.alpha * (x - self.y)
        return self.y


class GraspModel:
    """Friction-limited holding of an object squeezed between opposing contacts.

    PyBullet's point contacts let a squeezed object creep out of a position-controlled
    grip, so while at least two links of ``gripper`` press on ``obj`` from opposing sides
    (normals at more than ~110 deg) each with more than ``f_on`` N, the object is tied to
    the most loaded link by a fixed constraint whose force limit is the Coulomb capacity
    ``mu * (sum of normal forces)``: a weak grip lets the object slip and fall, a grip
    released (below ``f_off`` N on either side) lets go. The contacts themselves stay
    active, so touch still reports the real squeeze.

    Args:
        client, obj: the object.
        gripper: the body whose links grip (the hand or a probe).
        mu: friction coefficient of the capacity.
        f_on, f_off: engage / release thresholds per side (N).
    """

    def __init__(self, client: int, obj: int, gripper: int, *, mu: float = 1.0,
                 f_on: float = 0.4, f_off: float = 0.15):
        if not (0 < f_off <= f_on and mu > 0):
            raise ConfigError("GraspModel: need mu > 0 and 0 < f_off <= f_on")
        self.client, self.obj, self.gripper = client, obj, gripper
        self.mu, self.f_on, self.f_off = mu, f_on, f_off
        self.constraint: int | None = None
        self.link: int | None = None
        self.squeeze_n = 0.0  # total normal force from the gripper this step

    @property
    def held(self) -> bool:
        return self.constraint is not None

    def update(self, contacts=None) -> float:
        """Re-evaluate the grip from this step's contacts; returns the gripper's total
        normal force on the object (N). ``contacts``: getContactPoints(obj, gripper) if
        the caller already has them."""
        if contacts is None:
            contacts = p.getContactPoints(bodyA=self.obj, bodyB=self.gripper, physicsClientId=self.client)
        if not contacts and self.constraint is None:  # nothing touches, nothing held: most steps
            self.squeeze_n = 0.0
            return 0.0
        per_link: dict[int, list] = {}
        total = 0.0
        for c in contacts:
            f = c[9]
            if f <= 0:
                continue
            total += f
            acc = per_link.setdefault(c[4], [0.0, 0.0, 0.0, 0.0])
            acc[0] += f
            n = c[7]  # normal on B... from B to A: push on obj
            acc[1] += f * n[0]
            acc[2] += f * n[1]
            acc[3] += f * n[2]
        self.squeeze_n = total
        opposing = self._opposing(per_link, self.f_off if self.held else self.f_on)
        if self.held and not opposing:
            p.removeConstraint(self.constraint, physicsClientId=self.client)
            self.constraint = self.link = None
        elif not self.held and opposing:
            self._attach(max(per_link, key=lambda k: per_link[k][0]))
        if self.held:
            p.changeConstraint(self.constraint, maxForce=self.mu * total, physicsClientId=self.client)
        return total

    @staticmethod
    def _opposing(per_link: dict, threshold: float) -> bool:
        """Two links of ``per_link`` ({link: [force N, force-weighted normal x, y, z]}) above
        ``threshold`` N press from opposing sides."""
        strong = []
        for f, *n in per_link.values():
            if f > threshold:
                n = np.array(n)
                strong.append((f, n / max(math.sqrt(n.dot(n)), 1e-12)))  # = np.linalg.norm(n)
        for i in range(len(strong)):
            for j in range(i + 1, len(strong)):
                if float(strong[i][1] @ strong[j][1]) < -0.35:
                    return True
        return False

    def _attach(self, link: int) -> None:
        c = self.client
        if link == -1:
            lpos, lorn = p.getBasePositionAndOrientation(self.gripper, physicsClientId=c)
        else:
            lpos, lorn = p.getLinkState(self.gripper, link, computeForwardKinematics=1, physicsClientId=c)[:2]
        opos, oorn = p.getBasePositionAndOrientation(self.obj, physicsClientId=c)
        ipos, iorn = p.invertTransform(lpos, lorn)
        rpos, rorn = p.multiplyTransforms(ipos, iorn, opos, oorn)
        self.constraint = p.createConstraint(self.gripper, link, self.obj, -1, p.JOINT_FIXED, [0, 0, 0],
                                             rpos, [0, 0, 0], rorn, [0, 0, 0, 1], physicsClientId=c)
        self.link = link

    def release(self) -> None:
        if self.held:
            p.removeConstraint(self.constraint, physicsClientId=self.client)
            self.constraint = self.link = None


# --------------------------------------------------------------------------- scripted motion
def min_jerk(s: float) -> float:
    """Minimum-jerk profile 0..1 (the smooth speed profile of human reaching)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def phase_at(bounds: list[float], t: float) -> tuple[int, float]:
    """The phase ``k`` a scripted move is in at ``t`` (``bounds``: its phases' increasing
    start times as Python floats, the last one the end; clamped to the first and last
    phase) and how far along it the min-jerk move is, 0..1."""
    k = min(max(bisect.bisect_right(bounds, t) - 1, 0), len(bounds) - 2)
    return k, min_jerk((t - bounds[k]) / (bounds[k + 1] - bounds[k]))


class Tremor:
    """Slow random wrist wobble (m): a sum of a few random sinusoids, 0.5-3 Hz."""

    def __init__(self, rng: np.random.Generator, amplitude_m: float, n: int = 4):
        self.amp = rng.normal(0, amplitude_m / math.sqrt(n), size=(n, 3))
        self.freq = rng.uniform(0.5, 3.0, size=(n, 1)) * 2 * math.pi
        self.phase = rng.uniform(0, 2 * math.pi, size=(n, 3))

    def __call__(self, t: float) -> np.ndarray:
        return (self.amp * np.sin(self.freq * t + self.phase)).sum(axis=0)


class ForceRegulator:
    """How a person regulates a squeeze by feel: the closure creeps towards more (less)
    while the felt force is below (above) the target, with a reaction delay.

    ``step(target_n, felt_n, dt)`` returns the closure offset (dimensionless, the task
    scales it into joint angles or millimetres).
    """

    def __init__(self, gain_per_n_s: float, limit: float, delay_s: float = 0.12, dt_s: float = 1e-3,
                 rate_limit_per_s: float = 2.0):
        self.gain = gain_per_n_s
        self.limit = limit
        self.rate = rate_limit_per_s
        self.buffer = [0.0] * max(1, int(round(delay_s / dt_s)))
        self.i = 0
        self.u = 0.0

    def reset(self, u: float = 0.0) -> None:
        self.u = u
        self.buffer = [0.0] * len(self.buffer)

    def step(self, target_n: float, felt_n: float, dt_s: float) -> float:
        delayed = self.buffer[self.i]
        self.buffer[self.i] = felt_n
        self.i = (self.i + 1) % len(self.buffer)
        du = self.gain * (target_n - delayed) * dt_s
        du = max(-self.rate * dt_s, min(self.rate * dt_s, du))
        self.u = max(-self.limit, min(self.limit, self.u + du))
        return self.u


# --------------------------------------------------------------------------- hand postures
def _curl(q: np.ndarray, finger: str, mcp: float, pip: float, dip: float) -> None:
    from dexvitac_lib.bodies.human_hand import HUMAN_JOINTS

    q[HUMAN_JOINTS.index(f"{finger}_mcp_flex")] = mcp
    q[HUMAN_JOINTS.index(f"{finger}_pip")] = pip
    q[HUMAN_JOINTS.index(f"{finger}_dip")] = dip


class PinchFamily:
    """A family of pinch postures of one hand, indexed by the pad separation ``s`` (m).

    The thumb opposes ``fingers`` (their pads' mean). For a few separations the posture
    (4 thumb joints, one flexion pair shared by the opposing fingers, DIP = 0.7 x PIP as
    in human finger coupling) is found by a random search then a local optimisation of
    pad distance and pad facing, each seeded by the previous one so the family is
    continuous; postures in between are interpolated. Fingers not in the pinch are
    curled out of the way. Built once per hand size and finger set (cached).

    Attributes (all in the wrist frame): ``seps`` (K,), ``q`` (K, 20) rad, ``mid`` (K, 3)
    m midpoint between thumb pad and fingers' pads, ``axis`` (K, 3) unit thumb -> fingers.
    """

    _cache: dict = {}

    def __init__(self, seps: np.ndarray, q: np.ndarray, mid: np.ndarray, axis: np.ndarray, fingers: tuple[str, ...]):
        self.seps, self.q, self.mid, self.axis, self.fingers = seps, q, mid, axis, fingers
        self._seps = [float(v) for v in seps]  # for bisect in at(), called every step
        # each segment's step, as at() interpolates it (the same differences, taken once)
        self._dq, self._dmid, self._daxis = (np.diff(np.asarray(v), axis=0) for v in (q, mid, axis))

    @classmethod
    def for_hand(cls, hand, fingers: tuple[str, ...] = ("index",),
                 seps: Sequence[float] = (0.005, 0.015, 0.03, 0.045, 0.06, 0.075), *,
                 narrow: bool = False) -> "PinchFamily":
        """The family for ``hand``. ``narrow``: for small objects, put reaching the
        separation before squarely facing pads (this hand's thumb cannot face the index
        squarely closer than ~3 cm) and grow the family from the widest posture down."""
        key = (hand.params, tuple(fingers), tuple(seps), narrow)
        if key not in cls._cache:
            cls._cache[key] = cls._load_or_build(hand, tuple(fingers), np.asarray(seps, float), narrow)
        return cls._cache[key]

    @classmethod
    def _load_or_build(cls, hand, fingers: tuple[str, ...], seps: np.ndarray, narrow: bool) -> "PinchFamily":
        """The family from the per-user temp cache (keyed by the hand, the request and
        this search's code), else searched (seconds) and cached atomically: every episode
        and worker process of a session would otherwise repeat the same search."""
        import hashlib
        import inspect
        import os
        import tempfile
        from dataclasses import asdict
        from pathlib import Path

        from dexvitac_lib.bodies.human_hand import human_hand_urdf

        code = inspect.getsource(cls._build) + inspect.getsource(cls._posture) + human_hand_urdf(hand.params)
        key = repr((sorted(asdict(hand.params).items()), fingers, seps.tolist(), narrow, code))
        digest = hashlib.sha1(key.encode()).hexdigest()[:16]
        folder = Path(tempfile.gettempdir()) / f"dexvitac_sim_{getattr(os, 'getuid', lambda: 0)()}"
        path = folder / f"pinch_family_{digest}.npz"
        try:
            with np.load(path) as z:
                return PinchFamily(z["seps"], z["q"], z["mid"], z["axis"], fingers)
        except (OSError, KeyError, ValueError):
            pass
        fam = cls._build(hand, fingers, seps, narrow)
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f"{path.stem}.{os.getpid()}.tmp.npz"
        np.savez(tmp, seps=fam.seps, q=fam.q, mid=fam.mid, axis=fam.axis)
        os.replace(tmp, path)
        return fam

    @staticmethod
    def _posture(x: np.ndarray, fingers: tuple[str, ...]) -> np.ndarray:
        q = np.zeros(20)
        q[0:4] = x[0:4]
        for f in ("index", "middle", "ring", "little"):
            if f in fingers:
                _curl(q, f, x[4], x[5], 0.7 * x[5])
            else:
                _curl(q, f, 1.3, 1.5, 1.0)
        return q

    @classmethod
    def _build(cls, hand, fingers: tuple[str, ...], seps: np.ndarray, narrow: bool = False) -> "PinchFamily":
        from scipy.optimize import minimize

        from dexvitac_lib.bodies.human_hand import JOINT_LIMITS_RAD

        saved_q = hand.joint_angles()
        saved_pose = hand.wrist_pose()
        wp, wq = saved_pose
        inv = p.invertTransform(wp.tolist(), wq.tolist())

        def geometry(x):
            hand.reset(q=cls._posture(x, fingers))
            out = []
            for f in ("thumb",) + fingers:
                pp, pq = hand.pad_frame(f)
                lp, lq = p.multiplyTransforms(inv[0], inv[1], pp.tolist(), pq.tolist())
                out.append((np.array(lp), quat_to_matrix(lq)[:, 2]))
            tp, tn = out[0]
            fp = np.mean([o[0] for o in out[1:]], axis=0)
            fn = np.mean([o[1] for o in out[1:]], axis=0)
            d = fp - tp
            L = float(np.linalg.norm(d))
            return tp, tn, fp, fn, L, d / max(L, 1e-9)

        def cost(x, s, x_prev):
            _, tn, _, fn, L, u = geometry(x)
            c = w_dist * (L - s) ** 2 + w_face * ((1 - tn @ u) + (1 + fn @ u)) + 0.01 * float(x @ x)
            if x_prev is not None:
                c += 0.3 * float((x - x_prev) @ (x - x_prev))
            return c

        lim = JOINT_LIMITS_RAD
        lo = np.concatenate([lim[:4, 0], [0.0, 0.0]])
        hi = np.concatenate([lim[:4, 1], [1.6, 1.8]])
        rng = np.random.default_rng(0)  # the search is part of the model, not the episode
        samples = rng.uniform(lo, hi, size=(1500, 6))
        geo = [geometry(x) for x in samples]
        qs, mids, axes = [], [], []
        x_prev = None
        w_dist, w_face = (1e4, 0.3) if narrow else (4e3, 1.0)
        order = np.argsort(-seps) if narrow else np.argsort(seps)
        for s in seps[order]:
            score = [abs(g[4] - s) * 40 + w_face * ((1 - g[1] @ g[5]) + (1 + g[3] @ g[5])) for g in geo]
            x0 = samples[int(np.argmin(score))] if x_prev is None else x_prev
            r = minimize(cost, x0, args=(s, x_prev), bounds=list(zip(lo, hi)), method="L-BFGS-B",
                         options={"maxiter": 60, **({"eps": 1e-4} if narrow else {})})
            x_prev = r.x
            tp, _, fp, _, _, u = geometry(r.x)
            qs.append(cls._posture(r.x, fingers))
            mids.append((tp + fp) / 2)
            axes.append(u)
        hand.reset(pos=saved_pose[0], quat=saved_pose[1], q=saved_q)
        back = np.argsort(order)  # rows in ascending separation again
        return PinchFamily(seps, np.array(qs)[back], np.array(mids)[back], np.array(axes)[back], fingers)

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q (20,), mid (3,), axis (3,)) for pad separation ``s`` m (interpolated, clamped)."""
        seps = self._seps
        s = min(max(float(s), seps[0]), seps[-1])
        i = min(max(bisect.bisect_left(seps, s) - 1, 0), len(seps) - 2)  # = np.searchsorted(seps, s) - 1
        w = (s - seps[i]) / (seps[i + 1] - seps[i])
        q = self.q[i] + w * self._dq[i]
        mid = self.mid[i] + w * self._dmid[i]
        ax = self.axis[i] + w * self._daxis[i]
        return q, mid, ax / math.sqrt(float(ax @ ax))


_EX = np.array([1.0, 0.0, 0.0])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross costs ~10x more for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def true_touch(client: int, hand) -> np.ndarray:
    """(5,) N: total contact normal force on each fingertip pad (thumb..little), the
    demonstrator's sense of touch when the rig gives none."""
    from dexvitac_lib.io.streams import FINGERS

    out = np.zeros(len(FINGERS))
    for i, f in enumerate(FINGERS):
        pts = p.getContactPoints(bodyA=hand.body, linkIndexA=hand.pad_link[f], physicsClientId=client)
        out[i] = sum(c[9] for c in pts)
    return out


def pad_corners(hand, finger: str) -> np.ndarray:
    """(4, 3) world positions of a pad face's corners (m)."""
    from dexvitac_lib.bodies.human_hand import PAD_SIZE_M

    pos, quat = hand.pad_frame(finger)
    R = quat_to_matrix(quat)
    half = np.array([[sx * PAD_SIZE_M[0] / 2, sy * PAD_SIZE_M[1] / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    return pos + half @ R.T


def pinch_prediction(hand, axis: np.ndarray, width_m: float, stiffness_n_m: float,
                     fingers: tuple[str, ...] = ("index",)) -> np.ndarray:
    """(5,) N: the squeeze a blind person expects in a two-sided pinch of an object of
    (seen) width ``width_m`` along ``axis`` (thumb -> fingers, unit): each side presses
    with ``stiffness_n_m`` times half the overlap of the pads' separation with the width.
    The separation is the pads' actual pose (proprioception, not touch): between the
    innermost corners of the (tilted) pad faces along ``axis``."""
    from dexvitac_lib.io.streams import FINGERS

    thumb = float((pad_corners(hand, "thumb") @ axis).max())
    others = float(np.mean([(pad_corners(hand, f) @ axis).min() for f in fingers]))
    f = stiffness_n_m * max(0.0, 0.5 * (width_m - (others - thumb)))
    out = np.zeros(len(FINGERS))
    out[0] = f
    for name in fingers:
        out[FINGERS.index(name)] = f / len(fingers)
    return out


def series(*stiffness_n_m: float) -> float:
    """Stiffness of springs in series, N/m."""
    return 1.0 / sum(1.0 / k for k in stiffness_n_m)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """xyzw quaternion of a rotation matrix (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R).tolist()  # floats: cheaper than numpy scalars
    t = r00 + r11 + r22
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12))
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return q / math.sqrt(q.dot(q))  # = np.linalg.norm(q), without its overhead


class Squeeze:
    """A person's pinch by feel: close at ``close_speed`` until the touch is felt, then
    regulate the squeeze force to a target by creeping the closure (reaction delay,
    limited rate), then open again. While pinching, the wrist yields towards the side
    that feels less (``offset``, m along thumb -> fingers), as a relaxed wrist does, so
    both sides end up pressing alike.

    ``step(t, thumb_n, fingers_n, target_n)`` returns the commanded pad separation (m).
    """

    def __init__(self, s_open: float, *, close_speed_m_s: float = 0.03, felt_n: float = 0.15,
                 gain_m_per_n_s: float = 0.008, delay_s: float = 0.08, rate_m_s: float = 0.02,
                 max_squeeze_m: float = 0.03, centring_m_per_n_s: float = 0.01, max_offset_m: float = 0.015,
                 dt_s: float = 1e-3):
        self.s_open = s_open
        self.close_speed = close_speed_m_s
        self.felt_n = felt_n
        self.reg = ForceRegulator(gain_m_per_n_s, max_squeeze_m, delay_s, dt_s, rate_m_s)
        self.centring = centring_m_per_n_s
        self.max_offset = max_offset_m
        self.dt = dt_s
        self.state = "open"
        self.s = s_open
        self.offset = 0.0
        self.s_contact: float | None = None
        self.contact_t: float | None = None

    def close(self) -> None:
        if self.state == "open":
            self.state = "closing"

    def open(self) -> None:
        self.state = "opening"

    def step(self, t: float, thumb_n: float, fingers_n: float, target_n: float) -> float:
        felt = 0.5 * (thumb_n + fingers_n)
        if self.state == "closing":
            self.s -= self.close_speed * self.dt
            if min(thumb_n, fingers_n) >= self.felt_n or self.s <= 0.0:  # both sides felt
                self.state, self.s_contact, self.contact_t = "squeezing", self.s, t
                self.reg.reset(0.0)
        elif self.state == "squeezing":
            self.s = self.s_contact - self.reg.step(target_n, felt, self.dt)
        elif self.state == "opening":
            self.s = min(self.s_open, self.s + 2 * self.close_speed * self.dt)
            if self.s >= self.s_open:
                self.state = "open"
        if self.state in ("closing", "squeezing"):
            # fingers pressing harder: shift the hand their way (+axis), so they back off and the thumb closes in
            self.offset += self.centring * (fingers_n - thumb_n) * self.dt
            self.offset = max(-self.max_offset, min(self.max_offset, self.offset))
        return max(self.s, 0.0)


class PinchPose:
    """Turns (pinch midpoint, thumb->finger axis, finger direction, separation) into a
    HandCommand for one hand's PinchFamily."""

    def __init__(self, family: PinchFamily):
        self.family = family
        self._frames: dict[bytes, np.ndarray] = {}  # (axis, forward) -> world pinch frame

    def _world_frame(self, axis_world: np.ndarray, forward_world: np.ndarray) -> np.ndarray:
        """(3, 3) columns: the unit axis, the forward direction made orthogonal to it, their
        cross product. Cached: most tasks pinch along a fixed axis every step."""
        a = np.asarray(axis_world, float)
        f = np.asarray(forward_world, float)
        key = a.tobytes() + f.tobytes()
        Rw = self._frames.get(key)
        if Rw is None:
            a = a / math.sqrt(float(a @ a))
            b = f - (f @ a) * a
            b = b / math.sqrt(float(b @ b))
            Rw = np.array([a, b, _cross(a, b)]).T
            if len(self._frames) >= 64:  # an axis that changes every step: keep the cache small
                self._frames.clear()
            self._frames[key] = Rw
        return Rw

    def command(self, target: np.ndarray, axis_world: np.ndarray, forward_world: np.ndarray,
                s: float, extra_rot: np.ndarray | None = None) -> HandCommand:
        q, mid, ax = self.family.at(s)
        Rw = self._world_frame(axis_world, forward_world)
        a_h = ax
        b_h = _EX - a_h[0] * a_h
        b_h = b_h / math.sqrt(float(b_h @ b_h))
        Rh = np.array([a_h, b_h, _cross(a_h, b_h)]).T
        R = Rw @ Rh.T
        if extra_rot is not None:
            R = extra_rot @ R
        return HandCommand(np.asarray(target, float) - R @ mid, matrix_to_quat(R), q)


def _subclasses(cls: type) -> list[type]:
    """Every subclass of ``cls``, recursively."""
    return [c for s in cls.__subclasses__() for c in (s, *_subclasses(s))]
