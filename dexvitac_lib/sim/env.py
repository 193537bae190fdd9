"""The closed-loop robot environment: a gymnasium ``Env`` of one task scene with the robot.

The only place that builds robot scenes: open-loop replay (:mod:`.replay`), policy
evaluation and the notebooks step this environment.

Configuration (:class:`EnvConfig`, validated): ``task`` (a name of ``sim.tasks.TASKS``),
``robot`` (a name of ``retarget.robots.ROBOTS``, default ``inspire_xarm6``), ``layout``
(the action layout, below), ``seed`` and ``operator`` (the scene: the task's hidden
parameters and object poses are drawn exactly as the rig draws them for that seed),
``camera_size`` ((width, height) px of the wrist fisheye, or None for no image), the
hand's servo model (:class:`~.robot.HandServoConfig`, None = the stiff legacy servo), the
arm's admittance (:class:`~.robot.AdmittanceConfig`, None = stiff), the denoiser's Eq. 4
settings and ``max_duration_s``. :meth:`EnvConfig.from_episode` rebuilds the scene of a
recorded episode from its ``sim_episode.json`` (task, seed, operator, camera size; the
hidden parameters are checked against the recording at reset).

Timing: physics at 1 kHz; one ``step`` lasts until the robot's tactile board completes
its next 60 Hz frame (16 or 17 physics steps), i.e. one dataset frame. Inside a step the
arm joint targets (IK of the commanded flange pose) and the hand targets are interpolated
linearly from the previous command, as a servo-rate trajectory generator does; the
low-level controllers (:meth:`~.robot.RobotPlatform.control_step`) run every physics step
(hand force loop, 1 kHz) or at their own rate (arm admittance, 250 Hz). ``reset`` first
holds the robot still for the denoiser's ``init_frames`` tactile frames (0.5 s), the tare
a real system does at start-up; the task's statistics start after it.

Observations (``spaces.Dict``), named and in the units of the exported dataset
(:mod:`dexvitac_lib.dataset.export`):

=============================  ===========  =======  =========================================
key                            shape        dtype    content
=============================  ===========  =======  =========================================
``observation.images.fisheye`` (H, W, 3)    uint8    wrist fisheye RGB (JPEG round trip, q 90)
``observation.tactile``        (5, 8, 16)   float32  pad forces, N, denoised online
                                                     (:class:`~dexvitac_lib.process.denoise.StreamingDenoiser`,
                                                     the offline Eq. 4 parameters)
``observation.state``          (N_arm + 6,) float32  arm joints then hand actuators, rad
                                                     (names :attr:`RobotEnv.state_names`)
=============================  ===========  =======  =========================================

(the image key only with a camera.)

Action layouts (``Box`` float32; names :data:`ACTION_NAMES`):

* ``"position"`` (13,): flange position x, y, z (m) and quaternion qx, qy, qz, qw in the
  arm base frame, then the 6 hand actuators (rad) - the dataset's ``action`` feature.
* ``"force_target"`` (18,): the same 13, then a target normal force per pad (N, thumb,
  index, middle, ring, little; 0 = none) - the dataset's ``action`` then ``action.force_target``
  features (``features.ACTION_LAYOUTS``, listed in meta/info.json): on a grasp (the
  thumb's target set) the hand's force loop closes each pad onto its target; on a press
  (fingers only) the arm's admittance holds their sum along the pads' normals
  (``sim.robot.RobotPlatform.press_force_ref``).

``info``: ``t_s`` (s since the tare), ``success`` and ``reason`` (the task's outcome if the
episode ended now), ``stats`` (the task's statistics: its public scalar and small array
attributes, e.g. ``peak_n``, ``coverage``), ``pad_force_n`` (5,) true pad forces,
``hand_force_units`` the hand's force readings (0..1000), ``ik_err_mm``, ``arm_offset_m``
(the admittance offset, (3,) m, world). ``terminated`` is never set (a task is judged at
the end); ``truncated`` once ``max_duration_s`` have passed.

Speed (CPU, one thread): a reset takes ~5-8 s (scene, hand URDF, tare); stepping runs at
~0.1-0.2x real time on this project's shared 2-core machine (erasing_0001: 13.3 s
simulated in 63-120 s wall, camera off), dominated by the 150-iteration solver and the
pads' taxel model at 1 kHz.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dexvitac_lib.process.denoise import DenoiseConfig, StreamingDenoiser
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.features import ACTION_LAYOUTS, EE_COLUMNS, FORCE_TARGET_COLUMNS, hand_columns
from dexvitac_lib.io.streams import FINGERS, TACTILE_SHAPE, FisheyeIntrinsics
from dexvitac_lib.sim import world
from dexvitac_lib.sim.robot import AdmittanceConfig, HandServoConfig, RobotPlatform

LAYOUTS = tuple(ACTION_LAYOUTS)
EE_NAMES, FORCE_TARGET_NAMES = EE_COLUMNS, FORCE_TARGET_COLUMNS
IMAGE_KEY, TACTILE_KEY, STATE_KEY = "observation.images.fisheye", "observation.tactile", "observation.state"
SIDECAR_FILE = "sim_episode.json"
JPEG_QUALITY = 90  # the rig's
MAX_FORCE_TARGET_N = 30.0
MAX_DURATION_FACTOR = 1.5  # the rig's RigConfig.max_duration_factor

# Where the robot starts when reset() is given no joints: per task, the flange pose (arm base
# frame, m / xyzw) at which the retargeted demonstrations of data/sample start (their median,
# rounded): so a policy starts where its training data did.
START_EE: dict[str, tuple[tuple[float, float, float], tuple[float, float, float, float]]] = {
    "erasing": ((0.255, 0.010, 0.245), (0.010, 0.819, -0.005, 0.573)),
    "fruit": ((0.303, 0.052, 0.325), (0.569, 0.656, -0.321, 0.377)),
    "insertion": ((0.335, 0.062, 0.299), (-0.120, 0.850, -0.095, 0.500)),
    "pipetting": ((0.382, 0.048, 0.413), (0.440, 0.725, -0.397, 0.340)),
}


def action_names(layout: str, actuators: tuple[str, ...]) -> tuple[str, ...]:
    """The names of an action layout's dimensions."""
    if layout not in LAYOUTS:
        raise ConfigError(f"unknown action layout {layout!r}; choose from {LAYOUTS}")
    names = (*EE_NAMES, *hand_columns(actuators))
    return names + FORCE_TARGET_NAMES if layout == "force_target" else names


@dataclass(frozen=True)
class EnvConfig:
    """One environment: scene, task, robot, action layout and controllers (see module doc).

    Attributes:
        task, robot, layout, seed, operator: the scene and what acts in it.
        camera_size: (width, height) px of the wrist fisheye, or None (no image key).
        hand_servo: the hand's servo model, None = the stiff legacy servo (URDF efforts).
        admittance: the arm's admittance, None = the stiff position-controlled arm.
        denoise: Eq. 4 settings of the online denoiser (the offline defaults).
        max_duration_s: truncation (default: the task's scripted duration x 1.5, the rig's).
        expect_hidden: the recorded hidden parameters (from_episode); reset checks them.
        scene: the recorded scene (``sim_episode.json``'s ``scene``, :meth:`Task.scene`):
            the first reset (or a reset with ``seed``) rebuilds exactly it, no random draws.
    """

    task: str = "erasing"
    robot: str = "inspire_xarm6"
    layout: str = "position"
    seed: int = 0
    operator: str | None = None
    camera_size: tuple[int, int] | None = (224, 224)
    hand_servo: HandServoConfig | None = field(default_factory=HandServoConfig)
    admittance: AdmittanceConfig | None = field(default_factory=AdmittanceConfig)
    denoise: DenoiseConfig = field(default_factory=DenoiseConfig)
    max_duration_s: float | None = None
    expect_hidden: dict[str, Any] | None = None
    scene: dict[str, Any] | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        from dexvitac_lib.bodies.robots import get_robot
        from dexvitac_lib.sim.tasks import TASKS

        if self.task not in TASKS:
            raise ConfigError(f"EnvConfig.task {self.task!r} unknown; known: {sorted(TASKS)}")
        get_robot(self.robot)
        if self.layout not in LAYOUTS:
            raise ConfigError(f"EnvConfig.layout {self.layout!r} unknown; choose from {LAYOUTS}")
        if self.camera_size is not None and (len(self.camera_size) != 2 or min(self.camera_size) < 16):
            raise ConfigError(f"EnvConfig.camera_size must be (width, height) >= 16 px or None, got {self.camera_size}")
        if self.max_duration_s is not None and self.max_duration_s <= 0:
            raise ConfigError(f"EnvConfig.max_duration_s must be > 0, got {self.max_duration_s}")
        if self.denoise.min_active_s > 0:
            raise ConfigError("EnvConfig.denoise.min_active_s must be 0 (it needs future frames)")

    @classmethod
    def from_episode(cls, bag_dir: str | Path, **overrides: Any) -> "EnvConfig":
        """The scene of a recorded simulated episode (its ``sim_episode.json``: task, seed,
        operator, camera size, hidden parameters); ``overrides`` set the other fields."""
        path = Path(bag_dir) / SIDECAR_FILE
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise RecordingError(path, f"no readable simulated-episode sidecar ({exc.__class__.__name__})") from None
        missing = [k for k in ("task", "seed", "operator", "hidden") if k not in meta]
        if missing:
            raise RecordingError(path, f"sidecar lacks {missing}")
        cam = meta.get("camera_size")
        kw: dict[str, Any] = {"task": meta["task"], "seed": int(meta["seed"]), "operator": meta["operator"],
                              "camera_size": tuple(cam) if cam else None, "expect_hidden": meta["hidden"],
                              "scene": meta.get("scene")}  # sidecars before scenes were written: re-drawn
        kw.update(overrides)
        return cls(**kw)


def task_stats(task) -> dict[str, Any]:
    """A task's statistics: its public float/bool attributes and small float/bool arrays
    (body ids, which are ints, and the scene geometry are left out)."""
    out: dict[str, Any] = {}
    for k, v in vars(task).items():
        if k.startswith("_") or k in ("hidden", "nominal_duration_s", "duration_s"):
            continue
        if isinstance(v, (bool, np.bool_)) or (isinstance(v, (float, np.floating)) and not isinstance(v, bool)):
            out[k] = v.item() if hasattr(v, "item") else v
        elif isinstance(v, np.ndarray) and v.ndim == 1 and v.size <= 16 and v.dtype.kind in "bf":
            out[k] = v.tolist()
    if hasattr(type(task), "coverage"):
        out["coverage"] = float(task.coverage)
    return out


class RobotEnv(gym.Env):
    """The task scene with the robot, stepped at the dataset's 60 Hz (see module doc).

    Args:
        config: the EnvConfig (default: erasing on inspire_xarm6, position layout).
    """

    metadata = {"render_modes": [], "render_fps": 60}

    def __init__(self, config: EnvConfig | None = None):
        from dexvitac_lib.bodies.robots import get_robot

        self.config = config or EnvConfig()
        robot = get_robot(self.config.robot)
        spec = robot.hand()
        from dexvitac_lib.bodies.handmodel import HandKinematics

        kin = HandKinematics(spec)
        self.actuators = tuple(spec.actuators)
        self.action_names = action_names(self.config.layout, self.actuators)
        self._n_arm = self._arm_dof(robot)
        self.state_names = tuple(f"arm_j{i + 1}" for i in range(self._n_arm)) + hand_columns(self.actuators)
        na = len(self.actuators)
        lo = np.concatenate([[-1.5] * 3, [-1.0] * 4, kin.lower]).astype(np.float32)
        hi = np.concatenate([[1.5] * 3, [1.0] * 4, kin.upper]).astype(np.float32)
        if self.config.layout == "force_target":
            lo = np.concatenate([lo, np.zeros(len(FINGERS), np.float32)])
            hi = np.concatenate([hi, np.full(len(FINGERS), MAX_FORCE_TARGET_N, np.float32)])
        self.action_space = spaces.Box(lo, hi, dtype=np.float32)
        obs = {TACTILE_KEY: spaces.Box(0.0, np.inf, TACTILE_SHAPE, np.float32),
               STATE_KEY: spaces.Box(-np.inf, np.inf, (self._n_arm + na,), np.float32)}
        if self.config.camera_size is not None:
            w, h = self.config.camera_size
            obs[IMAGE_KEY] = spaces.Box(0, 255, (h, w, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.client: int | None = None
        self.platform: RobotPlatform | None = None
        self.task = None
        self._tmp = tempfile.TemporaryDirectory(prefix="dexvitac_env_")
        self._resets = 0

    @staticmethod
    def _arm_dof(robot) -> int:
        import pybullet as p
        import pybullet_data

        c = p.connect(p.DIRECT)
        try:
            arm = p.loadURDF(f"{pybullet_data.getDataPath()}/{robot.arm_urdf}", useFixedBase=True, physicsClientId=c)
            return sum(p.getJointInfo(arm, i, physicsClientId=c)[2] == p.JOINT_REVOLUTE
                       for i in range(p.getNumJoints(arm, physicsClientId=c)))
        finally:
            p.disconnect(c)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Build the scene and tare the tactile board.

        Args:
            seed: the scene seed (default: ``config.seed`` on the first reset, then drawn
                from the env's generator).
            options: ``q_arm`` (N_arm,) rad and ``hand`` (6,) rad start joints (default:
                IK of :data:`START_EE` for the task, hand open).
        Returns:
            (observation, info).
        """
        from dexvitac_lib.sim.rig import _jsonable, _make_task, _rng

        super().reset(seed=seed)
        cfg = self.config
        scene_seed = seed if seed is not None else (cfg.seed if self._resets == 0 else int(self.np_random.integers(2**31)))
        self._resets += 1
        self._close_world()
        if cfg.scene is not None and scene_seed == cfg.seed:
            from dexvitac_lib.sim.tasks.base import Task

            task = Task.from_scene(cfg.scene)  # the recorded scene itself (hidden parameters, placements)
        else:
            task = _make_task(cfg.task, _rng(int(scene_seed), "task"), cfg.operator)
        if cfg.scene is None and cfg.expect_hidden is not None and scene_seed == cfg.seed and _jsonable(task.hidden) != cfg.expect_hidden:
            raise RecordingError(SIDECAR_FILE, f"the {cfg.task} scene rebuilt from seed {scene_seed} has hidden "
                                               f"parameters {task.hidden}, the recording {cfg.expect_hidden}")
        from dexvitac_lib.bodies.handmodel import MIN_SOLVER_ITERATIONS

        self.client = c = world.connect(solver_iterations=MIN_SOLVER_ITERATIONS)
        task.build(c, None)
        intr = FisheyeIntrinsics.equidistant(*cfg.camera_size) if cfg.camera_size is not None else None
        plat = RobotPlatform(c, cfg.robot, self._tmp.name, no_collision_with=(task.table,), camera=intr,
                             rng=_rng(int(scene_seed), "robot_tactile"), hand_servo=cfg.hand_servo,
                             admittance=cfg.admittance)
        if hasattr(task, "set_gripper"):  # grasp models hold objects against the robot hand
            task.set_gripper(plat.hand.body)
        self.task, self.platform = task, plat
        opts = options or {}
        hand = np.asarray(opts.get("hand", plat.kin.lower), float)
        if "q_arm" in opts:
            q = np.asarray(opts["q_arm"], float)
        else:
            pos, quat = START_EE[cfg.task]
            q = plat.solve_ik(np.array(pos), np.array(quat), q0=plat.arm_angles()).q[0]
        if q.shape != (self._n_arm,) or hand.shape != (len(self.actuators),):
            raise ConfigError(f"reset options: q_arm must be ({self._n_arm},) and hand ({len(self.actuators)},), "
                              f"got {q.shape} and {hand.shape}")
        plat.reset(q, hand)
        self._q_cmd, self._a_cmd = plat.arm_angles(), hand.copy()
        self._ik_err_mm = 0.0
        self._denoiser = StreamingDenoiser(cfg.denoise)
        self._seq = None
        self.t_s = 0.0
        self._dt = world.timestep(c)
        self._max_t = cfg.max_duration_s or MAX_DURATION_FACTOR * task.duration_s
        tactile = None
        while tactile is None:  # the tare: hold still until the denoiser has its initial window
            tactile = self._advance(self._q_cmd, self._q_cmd, self._a_cmd, self._a_cmd, None, judge=False)
        self.t_s = 0.0
        return self._observation(tactile), self._info()

    def step(self, action):
        """Apply one action for one tactile frame; returns (obs, 0.0, False, truncated, info).

        The reward is 0: success is judged by the task at the end (``info["success"]``)."""
        if self.platform is None:
            raise ConfigError("RobotEnv.step called before reset()")
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != self.action_space.shape or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {self.action_space.shape[0]} finite values "
                             f"({', '.join(self.action_names)}), got shape {a.shape}")
        n_ee = len(EE_NAMES)
        n_h = len(self.actuators)
        quat = a[3:7] / max(np.linalg.norm(a[3:7]), 1e-9)
        ik = self.platform.solve_ik(a[:3], quat, q0=self._q_cmd)
        self._ik_err_mm = float(ik.pos_err_mm[0])
        f = a[n_ee + n_h:] if self.config.layout == "force_target" else None
        return self.step_joints(ik.q[0], a[n_ee:n_ee + n_h], f)

    def step_joints(self, q_arm: np.ndarray, hand: np.ndarray, force_target: np.ndarray | None = None):
        """:meth:`step` with arm joint targets (N_arm,) rad instead of a flange pose (no IK):
        the oracle replay of a retargeted trajectory, whose ``arm_j*`` columns are the IK
        solution already. ``force_target`` (5,) N or None; same controllers, same returns."""
        if self.platform is None:
            raise ConfigError("RobotEnv.step called before reset()")
        q_new = np.asarray(q_arm, float)
        a_new = np.clip(np.asarray(hand, float), self.platform.kin.lower, self.platform.kin.upper)
        if q_new.shape != (self._n_arm,) or a_new.shape != (len(self.actuators),):
            raise ValueError(f"step_joints: q_arm must be ({self._n_arm},) and hand ({len(self.actuators)},), "
                             f"got {q_new.shape} and {a_new.shape}")
        f_new = None if force_target is None else np.clip(np.asarray(force_target, float), 0.0, MAX_FORCE_TARGET_N)
        tactile = None
        while tactile is None:
            tactile = self._advance(self._q_cmd, q_new, self._a_cmd, a_new, f_new, judge=True)
        self._q_cmd, self._a_cmd = q_new, a_new
        truncated = self.t_s >= self._max_t - 1e-9
        return self._observation(tactile), 0.0, False, bool(truncated), self._info()

    def close(self) -> None:
        self._close_world()
        self._tmp.cleanup()

    # ------------------------------------------------------------------ internals
    def _advance(self, q0, q1, a0, a1, force, judge: bool) -> np.ndarray | None:
        """Physics steps until the next tactile frame, interpolating the command; returns
        the newest denoised frame once the denoiser delivers one, else None."""
        plat = self.platform
        period = 1.0 / 60.0
        k = 0
        while True:
            k += 1
            w = min(1.0, k * self._dt / period)
            plat.control_step(q0 + w * (q1 - q0), a0 + w * (a1 - a0), force)
            self.t_s += self._dt
            if judge:
                self.task.on_step(self.client, self.t_s)
            fr = plat.last_frame
            if fr is not None and fr.seq != self._seq:
                self._seq = fr.seq
                clean = self._denoiser.push(fr.force)
                return clean[-1] if len(clean) else None

    def _observation(self, tactile: np.ndarray) -> dict[str, np.ndarray]:
        plat = self.platform
        obs = {TACTILE_KEY: np.asarray(tactile, np.float32),
               STATE_KEY: np.concatenate([plat.arm_angles(), plat.hand.actuators()]).astype(np.float32)}
        if self.config.camera_size is not None:
            import cv2

            rgb = plat._camera.render(self.client, *plat.camera_pose())
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            obs[IMAGE_KEY] = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return obs

    def _info(self) -> dict[str, Any]:
        plat = self.platform
        success, reason = self.task.outcome()
        adm = plat.admittance.x.copy() if plat.admittance is not None else np.zeros(3)
        return {"t_s": round(self.t_s, 6), "success": bool(success), "reason": str(reason),
                "stats": task_stats(self.task), "pad_force_n": plat.touch().copy(),
                "hand_force_units": plat.hand_force_readings(), "ik_err_mm": self._ik_err_mm, "arm_offset_m": adm}

    def _close_world(self) -> None:
        if self.platform is not None:
            self.platform.close()
        if self.client is not None:
            world.disconnect(self.client)
        self.platform = self.client = self.task = None
