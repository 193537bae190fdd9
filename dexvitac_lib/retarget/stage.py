"""The retarget stage: aligned episodes -> robot trajectories (paper Eq. 1-3).

Per anchor (tactile frame) of an aligned episode (``sync.py``'s ``aligned.parquet``):

- hand: the glove message ``glove_index`` -> F_H (:mod:`.human`: joint angles, pad
  centres in the wrist frame) -> F_R (:class:`.ik.HandRetargeter`, targets scaled by
  robot / human hand length) -> actuator angles; with the episode's denoised tactile,
  contact-aware F_R (:mod:`.contact`) on the frames where the human's pads touch and on
  their approach, whose wrist offset joins the arm's target below (the report's
  ``contact_alignment``: robot vs human pads on contact frames, ``wrist_offset_mm`` and
  ``max_step``, the alignment's largest change in one frame);
- arm: the T265 message ``pose_index``, relative to the first anchor's pose, -> Eq. 2-3
  (:func:`.arm.incremental_ee_poses`, frame-consistent form unless ``literal_eq3``) for
  the tracker frame, composed with the fixed tracker -> flange transform (the T265 sits
  on the back of the human wrist; the robot hand's base replaces the wrist) -> flange
  pose in the arm base frame -> :class:`.arm.ArmIK` (targets beyond the reach are
  clamped onto it and flagged).

Output per episode, ``OUT/<episode_id>/``:

``retargeted.parquet`` (one row per anchor, columns :func:`retarget_columns`):
    ``t_anchor_ns`` int64; the hand actuators ``hand_<name>`` rad - Inspire:
    ``hand_thumb_yaw, hand_thumb_pitch, hand_index, hand_middle, hand_ring,
    hand_little`` (the proximal joints; couplings give the rest), Allegro-like:
    ``hand_<actuator>`` = ``hand_index_j0 .. hand_thumb_j3``; ``ee_x, ee_y, ee_z`` m and
    ``ee_qx, ee_qy, ee_qz, ee_qw`` - the flange pose the arm joints reach, arm base
    frame; ``arm_j1 .. arm_jN`` rad; ``fingertip_err_mm`` (mean over fingers of the
    robot pad-centre error against the scaled human targets); flags ``glove_held``
    (no glove match, non-finite or frozen glove values: the previous hand frame held),
    ``pose_held`` (no pose match or confidence 0: previous pose held), ``ee_clamped``
    (target beyond the arm's reach, pulled onto it) and ``unreachable`` (clamped, or
    IK error above its tolerance).
``retarget_report.json``: counts of every flag, error statistics, the calibration used.

Calibration (the T265 odometry frame in the arm base frame, R_c2b, and where the
tracker starts): from a JSON file when given (``R_c2b``, optionally ``tracker0_pos`` /
``tracker0_quat``, e.g. from :func:`.arm.calibrate_r_c2b`); or from a *provider*, a
callable ``(bag_dir, robot, p0, R0) -> (R_c2b, tracker0_pos, tracker0_quat, source) | None``
asked per episode (the pipeline passes :func:`dexvitac_lib.sim.replay.sim_mount_calibration`,
the simulated rig's exact mounting, which answers None for a real recording); else the
operator is assumed to have started with the hand posed like the robot hand at the arm's home.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping, TypedDict

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from dexvitac_lib.io import features
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.features import EE_COLUMNS
from dexvitac_lib.io.streams import FINGERS
from dexvitac_lib.parallel import Executor, map_episodes
from dexvitac_lib.process.sync import SESSION_REPORT_FILE, read_session_report
from dexvitac_lib.reports import StageReport
from dexvitac_lib.bodies.arm_ik import ArmIK
from dexvitac_lib.retarget.arm import incremental_ee_poses
from dexvitac_lib.retarget.contact import ContactConfig, ContactRetargeter, alignment_errors, contact_schedule
from dexvitac_lib.retarget.human import f_h, frozen_frames
from dexvitac_lib.retarget.ik import HUMAN_TO_ROBOT_R, HandRetargeter, IKConfig, human_to_robot_targets
from dexvitac_lib.bodies.robots import RobotConfig, get_robot
from dexvitac_lib.safety import check_disjoint
from dexvitac_lib.bodies.human_hand import HandParams, t265_mount_in_wrist
from dexvitac_lib.bodies.glove import GloveCalibration, load_glove_calibrations

RETARGETED_FILE = "retargeted.parquet"
REPORT_FILE = "retarget_report.json"
FLAG_COLUMNS = ("glove_held", "pose_held", "ee_clamped", "unreachable")


# ------------------------------------------------------------------ columns ----
def hand_columns(robot: str | RobotConfig) -> tuple[str, ...]:
    """``hand_<actuator>`` per actuator of the robot's hand (Inspire: the ``_proximal``
    suffix dropped, e.g. ``hand_index``)."""
    cfg = get_robot(robot) if isinstance(robot, str) else robot
    return features.hand_columns(cfg.hand().actuators)


def retarget_columns(robot: str | RobotConfig, n_arm_joints: int) -> tuple[str, ...]:
    """The exact column order of ``retargeted.parquet`` for ``robot``."""
    return (("t_anchor_ns",) + hand_columns(robot) + EE_COLUMNS
            + tuple(f"arm_j{i + 1}" for i in range(n_arm_joints)) + ("fingertip_err_mm",) + FLAG_COLUMNS)


# -------------------------------------------------------------- calibration ----
@dataclass(frozen=True)
class ArmCalibration:
    """The T265 odometry frame in the arm base frame.

    R_c2b: (3, 3) rotation {cam} (odometry frame) -> {base}. tracker0_pos (3,) m /
    tracker0_quat (4,) xyzw: the T265's pose at the episode's first anchor, in {base}
    (None: the robot-home default). source: where it came from (for the report).
    """

    R_c2b: np.ndarray
    tracker0_pos: np.ndarray | None = None
    tracker0_quat: np.ndarray | None = None
    source: str = "given"

    def __post_init__(self):
        R = np.asarray(self.R_c2b, float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ConfigError(f"calibration R_c2b must be a 3x3 rotation, got {R.tolist()}")
        if (self.tracker0_pos is None) != (self.tracker0_quat is None):
            raise ConfigError("calibration: give both tracker0_pos and tracker0_quat, or neither")

    @classmethod
    def load(cls, path: str | Path) -> "ArmCalibration":
        """Read ``{"R_c2b": [[...]x3], "tracker0_pos"?: [3], "tracker0_quat"?: [4]}``."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
            return cls(np.asarray(doc["R_c2b"], float),
                       None if doc.get("tracker0_pos") is None else np.asarray(doc["tracker0_pos"], float),
                       None if doc.get("tracker0_quat") is None else np.asarray(doc["tracker0_quat"], float),
                       source=str(path))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RecordingError(path, f"calibration file unreadable ({exc.__class__.__name__}: {exc})") from None

    def to_dict(self) -> dict[str, Any]:
        return {"R_c2b": np.round(np.asarray(self.R_c2b), 9).tolist(), "source": self.source,
                "tracker0_pos": None if self.tracker0_pos is None else np.round(self.tracker0_pos, 9).tolist(),
                "tracker0_quat": None if self.tracker0_quat is None else np.round(self.tracker0_quat, 9).tolist()}


CalibrationProvider = Callable[..., "tuple[np.ndarray, np.ndarray, np.ndarray, str] | None"]
#: ``(bag_dir, operator) -> GloveCalibration | None`` asked per episode (None: nominal).
GloveCalibrationProvider = Callable[[Path, str], "GloveCalibration | None"]


@lru_cache(maxsize=4)
def _t265_in_wrist(params: HandParams) -> tuple[np.ndarray, np.ndarray]:
    """The T265 mount in the human wrist frame (position, rotation), from the hand model."""
    pos, quat = t265_mount_in_wrist(params)
    return np.asarray(pos), Rotation.from_quat(quat).as_matrix()


def _pose(pos, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, pos
    return T


def tracker_to_flange(robot: RobotConfig, params: HandParams = HandParams()) -> np.ndarray:
    """(4, 4) the arm flange in the T265 frame: T265 -> human wrist (the mount) -> robot
    hand base (same origin, axes by ``ik.HUMAN_TO_ROBOT_R``) -> flange (the hand mount)."""
    m_pos, m_R = _t265_in_wrist(params)
    wrist_to_hand = _pose(np.zeros(3), HUMAN_TO_ROBOT_R.T)  # robot axes in the human wrist frame
    flange_to_hand = _pose(robot.mount_pos, Rotation.from_quat(robot.mount_quat).as_matrix())
    return np.linalg.inv(_pose(m_pos, m_R)) @ wrist_to_hand @ np.linalg.inv(flange_to_hand)


# ------------------------------------------------------------------- config ----
@dataclass(frozen=True)
class RetargetConfig:
    """Stage settings.

    human: the operator's hand model (its length sets the human -> robot scale).
    ik: F_R solver settings. literal_eq3: Eq. 3 exactly as printed (see ``arm``).
    warmup_iters: IK passes on the first target before the trajectory starts.
    ik_starts: start configurations tried (home + seeded random); preview_stride: every
    how many frames each start is previewed over the trajectory.
    contact: contact-aware F_R (:mod:`.contact`) on the frames where the human's pads
    touch and their approach (needs the episode's denoised tactile), or None for plain F_R
    everywhere.
    """

    human: HandParams = field(default_factory=HandParams)
    ik: IKConfig = field(default_factory=IKConfig)
    literal_eq3: bool = False
    warmup_iters: int = 8
    ik_starts: int = 24
    preview_stride: int = 15
    contact: ContactConfig | None = field(default_factory=ContactConfig)

    def __post_init__(self):
        if min(self.warmup_iters, self.ik_starts, self.preview_stride) < 1:
            raise ConfigError(f"RetargetConfig.warmup_iters, ik_starts and preview_stride must be >= 1, got "
                              f"{self.warmup_iters}, {self.ik_starts}, {self.preview_stride}")


class Retargeter:
    """The per-robot machinery, built once and reused over episodes: hand F_R, the arm's
    IK in its own PyBullet client (arm base = that client's world), tracker -> flange.

    Args:
        robot: a name in ``retarget.robots.ROBOTS`` (ConfigError listing them otherwise).
    """

    def __init__(self, robot: str, config: RetargetConfig = RetargetConfig()):
        import pybullet as p

        self.robot = get_robot(robot)
        self.config = config
        self.spec = self.robot.hand()
        self.hand = HandRetargeter(self.spec, config.ik)
        self.contact = None if config.contact is None else ContactRetargeter(self.spec, config.contact)
        self._client = p.connect(p.DIRECT)
        self.arm = ArmIK(self._client, self.robot.arm_urdf, self.robot.ee_link)
        self.G = tracker_to_flange(self.robot, config.human)
        self.columns = retarget_columns(self.robot, len(self.arm.joints))

    def close(self) -> None:
        import pybullet as p

        if p.isConnected(self._client):
            p.disconnect(self._client)

    def __enter__(self) -> "Retargeter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def home_calibration(self, R0: np.ndarray) -> ArmCalibration:
        """The default without a file: the T265 starts where it would sit on a human
        hand posed like the robot hand at the arm's home joints."""
        pos, quat = self.arm.fk(self.arm.home)
        tracker0 = _pose(pos, Rotation.from_quat(quat).as_matrix()) @ np.linalg.inv(self.G)
        return ArmCalibration(tracker0[:3, :3] @ R0.T, tracker0[:3, 3], Rotation.from_matrix(tracker0[:3, :3]).as_quat(),
                              source="robot home (operator assumed to start in the robot hand's pose)")

    def _start_configuration(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """Arm joints to start the trajectory ``pos`` (N, 3), ``quat`` (N, 4) from.

        IK on the first target from the home and from a few seeded random configurations
        (joints with a range over 2 pi drawn within (-pi, pi]); each start is then run
        over every ``preview_stride``-th target, and the one with the fewest unreachable
        frames, then the largest margin to the joint limits, wins: a redundant arm's
        branch chosen at t = 0 decides whether a later wrist turn runs into a limit.
        """
        arm, cfg = self.arm, self.config
        lo, hi = arm.lower, arm.upper
        wide = hi - lo >= 2 * np.pi
        rng = np.random.default_rng(0)
        starts = [arm.home] + list(rng.uniform(np.where(wide, -np.pi, lo), np.where(wide, np.pi, hi),
                                               (cfg.ik_starts - 1, len(lo))))
        sub = slice(None, None, cfg.preview_stride)
        best, best_key = arm.home, None
        for q0 in starts:
            first = arm.solve(np.repeat(pos[:1], cfg.warmup_iters, 0), np.repeat(quat[:1], cfg.warmup_iters, 0), q0=q0)
            if first.unreachable[-1] and best_key is not None:
                continue
            q = np.where(wide, (first.q[-1] + np.pi) % (2 * np.pi) - np.pi, first.q[-1])  # same pose, centred
            preview = arm.solve(pos[sub], quat[sub], q0=q)
            margin = float(np.min(np.minimum(preview.q - lo, hi - preview.q)))
            key = (-int(preview.unreachable.sum()), margin)
            if best_key is None or key > best_key:
                best, best_key = q, key
        return best

    # -------------------------------------------------------------- per episode
    def run(self, glove_deg: np.ndarray, glove_frozen: np.ndarray, pos: np.ndarray, quat: np.ndarray,
            pose_held: np.ndarray, t_anchor_ns: np.ndarray, calibration: ArmCalibration | CalibrationProvider | None,
            glove_calibration: GloveCalibration | None = None, bag_dir: str | Path | None = None,
            pad_force_n: np.ndarray | None = None) -> tuple[pd.DataFrame, dict[str, Any]]:
        """Retarget one episode's anchor-aligned samples.

        Args:
            glove_deg: (N, 20) ergonomics at the anchors, NaN rows = no glove sample.
            glove_frozen: (N,) the glove message repeats its predecessor exactly.
            pos, quat: (N, 3) m and (N, 4) xyzw T265 odometry at the anchors (held rows
                already filled); pose_held: (N,) bool.
            t_anchor_ns: (N,) int64.
            calibration: a calibration, a provider asked with ``bag_dir`` (module docstring), or
                None = home.
            pad_force_n: (N, 5) the human's denoised pad forces at the anchors, N
                (``FINGERS`` order): with ``config.contact``, contact-aware F_R; None = plain.
        Returns:
            (the retargeted table, the report dict).
        """
        N = len(t_anchor_ns)
        human = f_h(glove_deg, self.config.human, glove_calibration)
        glove_held = human.held | glove_frozen
        targets = human_to_robot_targets(human.tips, self.config.human.scale, self.spec)
        # a held glove frame holds the previous hand solution exactly (non-finite targets
        # make F_R hold); frames before the first good one keep its targets
        after_first = np.arange(N) > np.argmax(~glove_held) if (~glove_held).any() else np.zeros(N, bool)
        targets[glove_held & after_first] = np.nan
        self.hand.reset()
        hand = self.hand.retarget(targets)
        err = pd.Series(hand.fingertip_err_mm).ffill().bfill().to_numpy()  # held: the held frame's error
        actuators, offset, contact = hand.actuators, np.zeros((N, 3)), None
        if self.contact is not None and pad_force_n is not None:
            force = np.asarray(pad_force_n, float)
            if force.shape != (N, len(FINGERS)):
                raise ConfigError(f"pad forces must be (N={N}, {len(FINGERS)}) N, got {force.shape}")
            pick = [FINGERS.index(f) for f in self.spec.fingers]
            unscaled = human.tips[:, pick] @ HUMAN_TO_ROBOT_R.T
            normals = human.normals[:, pick] @ HUMAN_TO_ROBOT_R.T
            t_s = (np.asarray(t_anchor_ns) - t_anchor_ns[0]) / 1e9
            touching = force[:, pick] > self.config.contact.contact_n
            plan = contact_schedule(force[:, pick], t_s, self.config.contact)
            free = targets.copy()
            bad = ~np.isfinite(free).all(axis=(1, 2))  # held glove frames: those frames hold
            self.contact.reset(hand.actuators[0])
            contact = self.contact.retarget(free, plan.gather(unscaled, bad), plan.gather(normals, bad), plan.weight,
                                            hand.actuators, t_s=t_s, open_m=plan.open_m)
            actuators, offset = contact.actuators, contact.offset_m

        R = Rotation.from_quat(quat).as_matrix()
        p_cam, R_cam = pos - pos[0], R @ R[0].T  # relative to the first anchor, in {cam}
        if calibration is None or callable(calibration):
            found = calibration(bag_dir, self.robot, pos[0], R[0]) if calibration and bag_dir is not None else None
            calibration = ArmCalibration(*found) if found is not None else self.home_calibration(R[0])
        elif calibration.tracker0_pos is None:
            home = self.home_calibration(R[0])
            calibration = ArmCalibration(calibration.R_c2b, home.tracker0_pos, home.tracker0_quat,
                                         source=f"{calibration.source}; start: {home.source}")
        R_t0 = Rotation.from_quat(calibration.tracker0_quat).as_matrix()
        p_trk, R_trk = incremental_ee_poses(p_cam, R_cam, calibration.tracker0_pos, R_t0, calibration.R_c2b,
                                            literal=self.config.literal_eq3)
        R_fl = R_trk @ self.G[:3, :3]
        R_mount = Rotation.from_quat(self.robot.mount_quat).as_matrix()
        # the contact alignment's wrist offset (hand base frame) moves the flange with it
        p_fl = p_trk + R_trk @ self.G[:3, 3] + np.einsum("nij,nj->ni", R_fl @ R_mount, offset)
        q_fl = Rotation.from_matrix(R_fl).as_quat()

        ik = self.arm.solve(p_fl, q_fl, q0=self._start_configuration(p_fl, q_fl))
        ee = np.array([np.concatenate(self.arm.fk(q)) for q in ik.q])
        ee[:, 3:] *= np.where(ee[:, 6:7] < 0, -1.0, 1.0)  # w >= 0

        data: dict[str, Any] = {"t_anchor_ns": np.asarray(t_anchor_ns, np.int64)}
        for i, c in enumerate(self.columns[1:1 + len(self.spec.actuators)]):
            data[c] = actuators[:, i]
        for i, c in enumerate(EE_COLUMNS):
            data[c] = ee[:, i]
        for i in range(ik.q.shape[1]):
            data[f"arm_j{i + 1}"] = ik.q[:, i]
        data["fingertip_err_mm"] = err
        data.update(glove_held=glove_held, pose_held=np.asarray(pose_held, bool), ee_clamped=ik.clamped,
                    unreachable=ik.unreachable)
        df = pd.DataFrame(data)[list(self.columns)]

        def stats(x):
            x = np.asarray(x, float)
            x = x[np.isfinite(x)]
            if not x.size:
                return None
            return {"mean": round(float(x.mean()), 3), "p95": round(float(np.percentile(x, 95)), 3),
                    "max": round(float(x.max()), 3)}

        report = {
            "robot": self.robot.name, "frames": N, "hand_columns": list(self.columns[1:1 + len(self.spec.actuators)]),
            "arm_joints": list(self.arm.joint_names),
            "glove_held": int(glove_held.sum()), "pose_held": int(np.sum(pose_held)),
            "ee_clamped": int(ik.clamped.sum()), "unreachable": int(ik.unreachable.sum()),
            "hand_limit_hit_frames": int((hand.limit_hits > 0).sum()),
            "fingertip_err_mm": stats(err), "arm_pos_err_mm": stats(ik.pos_err_mm),
            "arm_rot_err_deg": stats(ik.rot_err_deg),
            "human_hand_length_m": self.config.human.scale, "robot_hand_length_m": self.spec.hand_length_m,
            "target_scale": round(self.spec.hand_length_m / self.config.human.scale, 6),
            "calibration": calibration.to_dict(), "literal_eq3": self.config.literal_eq3,
            "contact_aware": contact is not None,
        }
        if contact is not None:
            after = alignment_errors(self.contact.kin, actuators, offset, unscaled, normals, touching)
            report.update(contact_frames=int(touching.any(axis=1).sum()),
                          wrist_offset_mm=stats(1e3 * np.linalg.norm(offset, axis=1)),
                          # the largest change in one frame: hand actuators (deg) and wrist offset (mm)
                          max_step={"actuator_deg": round(float(np.degrees(np.abs(np.diff(actuators, axis=0))).max(
                                        initial=0.0)), 3),
                                    "offset_mm": round(float(1e3 * np.linalg.norm(np.diff(offset, axis=0), axis=1).max(
                                        initial=0.0)), 3)},
                          contact_alignment={k: stats(v) for k, v in after.items()})
        return df, report


# ------------------------------------------------------------------- inputs ----
def _read_aligned(aligned: str | Path) -> tuple[pd.DataFrame, dict[str, Any], Path]:
    path = Path(aligned)
    f = path if path.suffix == ".parquet" else path / "aligned.parquet"
    try:
        table = pd.read_parquet(f)
    except (OSError, ValueError) as exc:
        raise RecordingError(f, f"aligned episode unreadable ({exc.__class__.__name__}: {exc})") from None
    missing = [c for c in ("t_anchor_ns", "glove_index", "pose_index") if c not in table.columns]
    if missing:
        raise RecordingError(f, f"aligned table lacks columns {missing}")
    rep_path = f.parent / "sync_report.json"
    report = json.loads(rep_path.read_text()) if rep_path.exists() else {}
    return table, report, f


def _at(index: pd.Series, n_messages: int, f: Path, stream: str) -> tuple[np.ndarray, np.ndarray]:
    """Nullable message positions -> (int positions with -1 for none, valid mask)."""
    idx = index.astype("Int64").to_numpy(dtype=np.int64, na_value=-1)
    bad = (idx >= n_messages) | (idx < -1)
    if bad.any():
        raise RecordingError(f, f"{stream}_index {int(idx[bad][0])} out of range: the bag has {n_messages} "
                                f"{stream} messages (aligned against another recording?)", stream)
    return idx, idx >= 0


def _hold(values: np.ndarray, valid: np.ndarray, f: Path, stream: str) -> np.ndarray:
    """Forward-fill rows where ``valid`` is False (leading ones take the first valid)."""
    if not valid.any():
        raise RecordingError(f, "no anchor has a usable message", stream)
    good = np.flatnonzero(valid)
    src = np.maximum.accumulate(np.where(valid, np.arange(len(valid)), 0))
    src[: good[0]] = good[0]
    return values[src]


def _glove_at_anchors(table: pd.DataFrame, episode, f: Path) -> tuple[np.ndarray, np.ndarray]:
    glove = episode["glove"].fields["ergonomics"].astype(float)
    gi, g_ok = _at(table["glove_index"], len(glove), f, "glove")
    ergo = np.where(g_ok[:, None], glove[np.maximum(gi, 0)], np.nan)
    frozen = np.where(g_ok, frozen_frames(glove)[np.maximum(gi, 0)], False)
    return ergo, frozen


def glove_at_anchors(aligned: str | Path, bag_dir: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The glove ergonomics the stage uses at each anchor: ``(N, 20)`` deg (NaN rows: no
    glove match) and ``(N,)`` bool frozen (the message repeats its predecessor)."""
    from dexvitac_lib.io import bag

    table, sync_rep, f = _read_aligned(aligned)
    ep = bag.read_episode(bag_dir or sync_rep["bag_dir"], ["glove"])
    bag.require_streams(ep, ["glove"])
    return _glove_at_anchors(table, ep, f)


def retarget_episode(aligned: str | Path, bag_dir: str | Path | None = None, robot: str | Retargeter = "inspire_xarm6",
                     out_dir: str | Path | None = None, *, calibration: ArmCalibration | CalibrationProvider | str | Path | None = None,
                     glove_calibration: GloveCalibration | None = None,
                     config: RetargetConfig = RetargetConfig(), denoised: str | Path | None = None) -> dict[str, Any]:
    """Retarget one aligned episode.

    Args:
        aligned: the episode's aligned dir (``aligned.parquet`` + ``sync_report.json``)
            or its ``aligned.parquet``.
        bag_dir: the episode's bag (default: ``bag_dir`` in its sync report).
        robot: a robot name (ConfigError listing the valid ones) or a :class:`Retargeter`.
        out_dir: where ``retargeted.parquet`` and ``retarget_report.json`` go (default:
            next to ``aligned``).
        calibration: an :class:`ArmCalibration`, its JSON file, or a provider (module
            docstring); None = the home calibration.
        glove_calibration: the operator's glove calibration; None = nominal.
        denoised: the episode's denoise dir (``denoised.npz``, one frame per anchor): the
            human's pad forces for contact-aware F_R; None = plain F_R.
    Returns:
        the report (also written), with ``episode_id``, ``bag_dir``, ``out_dir``.
    """
    from dexvitac_lib.io import bag

    table, sync_rep, f = _read_aligned(aligned)
    if bag_dir is None:
        if "bag_dir" not in sync_rep:
            raise RecordingError(f, "no bag_dir given and none in sync_report.json")
        bag_dir = sync_rep["bag_dir"]
    bag_dir = Path(bag_dir)
    episode_id = sync_rep.get("episode_id", f.parent.name)
    if isinstance(calibration, (str, Path)):
        calibration = ArmCalibration.load(calibration)
    ep = bag.read_episode(bag_dir, ["glove", "pose"])
    bag.require_streams(ep, ["glove", "pose"])
    ergo, frozen = _glove_at_anchors(table, ep, f)

    pose = ep["pose"]
    pi, p_ok = _at(table["pose_index"], len(pose), f, "pose")
    p_ok = p_ok & (pose.fields["confidence"][np.maximum(pi, 0)] > 0)
    pos = _hold(pose.fields["position"][np.maximum(pi, 0)], p_ok, f, "pose")
    quat = _hold(pose.fields["orientation"][np.maximum(pi, 0)], p_ok, f, "pose")
    if not np.isfinite(ergo).all(axis=1).any():
        raise RecordingError(f, "no anchor has a finite glove sample", "glove")

    pad_force = None
    if denoised is not None:
        from dexvitac_lib.process.denoise import read_denoised

        pad_force = np.asarray(read_denoised(denoised)["force"], np.float64).sum(axis=(2, 3))
        if len(pad_force) != len(table):
            raise RecordingError(Path(denoised), f"{len(pad_force)} denoised frames for {len(table)} aligned anchors")
    own = not isinstance(robot, Retargeter)
    engine = Retargeter(robot, config) if own else robot
    try:
        df, report = engine.run(ergo, frozen, pos, quat, ~p_ok, table["t_anchor_ns"].to_numpy(np.int64),
                                calibration, glove_calibration, bag_dir, pad_force)
    finally:
        if own:
            engine.close()
    out = Path(out_dir) if out_dir is not None else f.parent
    out.mkdir(parents=True, exist_ok=True)
    df.to_parquet(out / RETARGETED_FILE, index=False)
    report = {"episode_id": episode_id, "bag_dir": str(bag_dir), "aligned": str(f), "out_dir": str(out), **report}
    (out / REPORT_FILE).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    return report


_WORKER_ENGINES: dict[tuple, Retargeter] = {}


def _episode_job(args: tuple) -> dict[str, Any]:
    """One episode (in this or a pool process); never raises, returns a status record."""
    episode_id, task, aligned, bag_dir, robot, out, calibration, glove_cal, config, denoised = args
    key = (robot, config)
    try:
        if key not in _WORKER_ENGINES:  # one arm-IK client per process and robot
            _WORKER_ENGINES[key] = Retargeter(robot, config)
        r = retarget_episode(aligned, bag_dir, _WORKER_ENGINES[key], out, calibration=calibration,
                             glove_calibration=glove_cal, config=config, denoised=denoised)
        return {"status": "retargeted", "task": task,
                **{k: r[k] for k in ("episode_id", "frames", *FLAG_COLUMNS, "fingertip_err_mm")}}
    except (RecordingError, ConfigError) as exc:  # reported, never dropped
        return {"episode_id": episode_id, "task": task, "status": "error", "reason": str(exc)}


class RetargetSummary(TypedDict):
    """The retargeting stage's :class:`~dexvitac_lib.reports.StageReport` summary."""

    robot: str
    session_dir: str
    aligned_root: str
    totals: dict[str, int]  # frames and every flag column, summed over the retargeted episodes


def retarget_session(aligned_root: str | Path, session_dir: str | Path | None = None, robot: str = "inspire_xarm6",
                     out_dir: str | Path | None = None, progress: bool = True, *,
                     calibration: ArmCalibration | CalibrationProvider | str | Path | None = None,
                     glove_calibration: GloveCalibrationProvider | Mapping[str, GloveCalibration] | str | Path | None = None,
                     config: RetargetConfig = RetargetConfig(), workers: int | Executor = 1,
                     denoised_root: str | Path | None = None) -> StageReport[RetargetSummary]:
    """Retarget every aligned episode of a session into ``out_dir/<episode_id>/``.

    Args:
        aligned_root: the alignment stage's output root.
        session_dir: the recorded session (default: ``session_dir`` of
            ``aligned_root/session_report.json``).
        robot: a robot name (ConfigError listing the valid ones). out_dir: output root.
        calibration: one calibration for every episode (file or object), a provider asked per
            episode, or None (home).
        glove_calibration: the operators' glove calibrations: a file of
            :func:`~dexvitac_lib.bodies.glove.save_glove_calibrations`, a mapping operator ->
            calibration (operators not in it: nominal), a provider asked per episode with
            ``(bag_dir, operator)`` (the pipeline passes
            :func:`dexvitac_lib.sim.replay.sim_glove_calibration`), or None (nominal).
        workers: episodes in parallel (processes; 1 = here) or an Executor.
        denoised_root: the denoise stage's output root (``<episode_id>/denoised.npz``) for
            contact-aware F_R (episodes without one: plain F_R); None = plain everywhere.
    Returns:
        the stage's :class:`~dexvitac_lib.reports.StageReport`, also written as
        ``out_dir/retarget_report.json``: ``details`` per episode status and counts,
        ``failed`` {episode_id: reason}, ``summary``: robot, session_dir, aligned_root and
        ``totals`` of frames and every flag. Episodes with no aligned output are in
        ``details`` as "missing" and in neither ``done`` nor ``failed`` (the alignment
        stage reported them).
    """
    from dexvitac_lib.io.session import load_session

    get_robot(robot)  # unknown robot: ConfigError listing the valid names, before any work
    root = Path(aligned_root)
    if out_dir is None:
        raise ConfigError("retarget_session: out_dir is required")
    if session_dir is None:
        try:
            session_dir = read_session_report(root).summary["session_dir"]
        except (RecordingError, KeyError):
            raise ConfigError(f"{root}: no session_dir in {SESSION_REPORT_FILE}; pass the session (--session)") from None
    sess = load_session(session_dir)
    if isinstance(calibration, (str, Path)):
        calibration = ArmCalibration.load(calibration)
    if isinstance(glove_calibration, (str, Path)):
        glove_calibration = load_glove_calibrations(glove_calibration)
    glove_for = (glove_calibration if callable(glove_calibration)
                 else lambda _bag, op, cals=dict(glove_calibration or {}): cals.get(op))
    out = Path(out_dir)
    check_disjoint([root, sess.root], out)  # never write into what is read
    results: list[dict[str, Any]] = []
    jobs = []
    for rec in sess.episodes:
        a = root / rec.episode_id
        if (a / "aligned.parquet").exists():
            jobs.append((rec.episode_id, rec.task, a, sess.episode_dir(rec), robot, out / rec.episode_id, calibration,
                         glove_for(sess.episode_dir(rec), rec.operator), config,
                         den if denoised_root is not None and (den := Path(denoised_root) / rec.episode_id).is_dir()
                         else None))
        else:
            results.append({"episode_id": rec.episode_id, "task": rec.task, "status": "missing",
                            "reason": "not aligned"})
    results += map_episodes(_episode_job, jobs, workers, f"retarget ({robot})", progress, inputs=lambda j: j[2:4],
                            outputs=[out], lost=lambda j, why: {"episode_id": j[0], "task": j[1], "status": "error",
                                                                "reason": why})
    done = [r for r in results if r["status"] == "retargeted"]
    report = StageReport(
        "retarget", done=[r["episode_id"] for r in done],
        failed={r["episode_id"]: r["reason"] for r in results if r["status"] == "error"},
        summary=RetargetSummary(robot=robot, session_dir=str(session_dir), aligned_root=str(root),
                                totals={k: int(sum(r[k] for r in done)) for k in ("frames", *FLAG_COLUMNS)}),
        details=results)
    out.mkdir(parents=True, exist_ok=True)
    (out / REPORT_FILE).write_text(report.to_json() + "\n")
    return report


def retarget_aligned(aligned_root: str | Path, out_dir: str | Path, robot: str = "inspire_xarm6",
                     workers: int | Executor = 1, progress: bool = True, session_dir: str | Path | None = None,
                     **kw: Any) -> StageReport[RetargetSummary]:
    """:func:`retarget_session` with the argument order of the other stages' ``*_aligned``
    entry points (the session found from the aligned root's report)."""
    return retarget_session(aligned_root, session_dir, robot, out_dir, progress, workers=workers, **kw)
