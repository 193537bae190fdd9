"""The simulated DexViTac rig: one episode of one task, recorded like the real rig.

``run_episode`` steps a PyBullet world at 1 kHz with a task scene and the operator's
hand, lets the task's scripted demonstrator move the hand (reacting to what it feels),
and samples every sensor at its own rate and phase:

=========  =======  ===========================================================
stream     rate     what is sampled (true state) -> sensor model
=========  =======  ===========================================================
tactile    1 kHz    pad pressure maps -> TactileSensorModel -> 60 Hz frames
glove      120 Hz   hand joint angles -> GloveModel (Manus ergonomics)
pose       200 Hz   T265 mount pose -> T265Model (odometry in T265 axes)
camera     60 Hz    FisheyeCamera.render at the fisheye mount pose -> JPEG
=========  =======  ===========================================================

Each stream has its own SensorClock (latency, jitter, drift, drops). The samples that
reach the host go through ``record.record_offline`` (the same nodes, buffers and writer
as a live recording) into the episode's bag directory, next to the ground truth:
``truth.parquet`` (true time of every recorded message), ``tactile_truth.npz``
(noise-free force per recorded tactile frame) and ``sim_episode.json`` (seed, task,
operator, hidden parameters, outcome and each clock's true latency and epoch).

Everything random comes from one seed, split into independent generators per purpose,
so the same seed gives a byte-identical episode directory and turning the camera off
changes no other stream.
"""
from __future__ import annotations

import json
import math
import time
import zlib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import pandas as pd
import pybullet as p

from dexvitac_lib.io import record, truth
from dexvitac_lib.io.drivers.base import Source
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import STREAM_NAMES, STREAMS, TACTILE_SAMPLE_HZ, FisheyeIntrinsics, Sample
from dexvitac_lib.sim import world
from dexvitac_lib.sim.fisheye import FisheyeCamera
from dexvitac_lib.bodies.human_hand import HandParams, HumanHand
from dexvitac_lib.sim.sensors import (DEFAULT_CLOCKS, ClockConfig, GloveConfig, GloveModel, SensorClock, Stamps, T265Config, T265Model)
from dexvitac_lib.bodies.glove import GloveCalibration
from dexvitac_lib.sim.tactile import HandPads, TactileSensorConfig, TactileSensorModel
from dexvitac_lib.sim.tasks import RECORDABLE
from dexvitac_lib.sim.tasks.base import OPERATORS

_NS = 1_000_000_000
SIM_EPOCH_NS = 1_767_258_000 * _NS
"""Host clock at the start of an episode when no session clock is given
(2026-01-01 09:00 UTC): a fixed, plausible ROS time so that stamps are deterministic."""
SIDECAR_FILE = "sim_episode.json"


@dataclass(frozen=True)
class RigConfig:
    """Sensor models and recording settings of the simulated rig.

    Attributes:
        clocks: stream -> ClockConfig (latency, jitter, drift, drops).
        tactile: LongLin-96 pad and board model.
        glove: Manus glove model.
        t265: T265 odometry model.
        jpeg_quality: camera JPEG quality (0-100).
        timestep_s: physics step (s); the tactile board samples once per step.
        max_duration_factor: an episode whose task never says done stops at this many
            times the task's scripted duration.
    """

    clocks: dict[str, ClockConfig] = field(default_factory=lambda: dict(DEFAULT_CLOCKS))
    tactile: TactileSensorConfig = TactileSensorConfig()
    glove: GloveConfig = GloveConfig()
    t265: T265Config = T265Config()
    jpeg_quality: int = 90
    timestep_s: float = 1e-3
    max_duration_factor: float = 1.5

    def __post_init__(self) -> None:
        missing = set(STREAM_NAMES) - set(self.clocks)
        if missing:
            raise ConfigError(f"RigConfig.clocks lacks streams {sorted(missing)}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"RigConfig.jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if abs(self.timestep_s * TACTILE_SAMPLE_HZ - 1.0) > 1e-9:
            raise ConfigError(f"RigConfig.timestep_s must be the tactile sample period "
                              f"{1 / TACTILE_SAMPLE_HZ} s, got {self.timestep_s}")
        if self.max_duration_factor < 1.0:
            raise ConfigError(f"RigConfig.max_duration_factor must be >= 1, got {self.max_duration_factor}")


@dataclass
class EpisodeOutcome:
    """What was run and how it ended, shared by a simulated and a written episode.

    Attributes:
        task, seed, operator: what was run.
        success, reason: the task's judgement.
        hidden: the task's hidden physical parameters.
    """

    task: str
    seed: int
    operator: str
    success: bool
    reason: str
    hidden: dict[str, Any]


@dataclass
class EpisodeResult(EpisodeOutcome):
    """What one simulated episode produced: its :class:`EpisodeOutcome` and

    Attributes:
        duration_s: simulated length of the episode (s).
        counts: stream -> messages written to the bag.
        dropped: stream -> samples lost between device and host.
        bag_dir: the episode's bag directory.
        wall_s: wall-clock seconds the episode took (not written to any file).
    """

    duration_s: float
    counts: dict[str, int]
    dropped: dict[str, int]
    bag_dir: Path
    wall_s: float = 0.0


class _SampleList(Source):
    """A finite in-memory Source: the rig's samples of one stream, in host-stamp order."""

    def __init__(self, stream: str, samples: list[Sample]):
        self.stream = stream
        self.samples = samples

    def __iter__(self) -> Iterator[Sample]:
        return iter(self.samples)


def _rng(seed: int, purpose: str) -> np.random.Generator:
    """An independent generator per purpose: changing one consumer leaves the others."""
    return np.random.default_rng([int(seed), zlib.crc32(purpose.encode())])


def operator_style(name: str):
    """The demonstrator style of a named operator (a ``tasks.base.Operator``).

    A style name of ``tasks.base.OPERATORS`` ("careful", "average", "brisk") is used as
    is; any other name (a person, "op1") is given one of those styles, chosen by a hash
    of the name: the same person keeps the same habits in every episode and session.
    """
    if name in OPERATORS:
        return OPERATORS[name]
    styles = sorted(OPERATORS)
    return replace(OPERATORS[styles[zlib.crc32(f"operator-style:{name}".encode()) % len(styles)]], name=name)


def _make_task(task_name: str, rng: np.random.Generator, operator: str | None):
    if task_name not in RECORDABLE:
        raise ConfigError(f"unknown task {task_name!r}; known: {sorted(RECORDABLE)}")
    return RECORDABLE[task_name](rng, operator=None if operator is None else operator_style(operator))


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding of a camera frame failed")
    return buf.tobytes()


def run_episode(task_name: str, seed: int, bag_dir: str | Path, *, camera: bool = True,
                camera_size: tuple[int, int] = (224, 224), operator: str | None = None,
                duration_s: float | None = None, start_ns: int | None = None,
                config: RigConfig | None = None) -> EpisodeResult:
    """Simulate and record one episode into ``bag_dir``.

    Args:
        task_name: a key of ``sim.tasks.RECORDABLE`` (a paper task or the calibration routine).
        seed: decides everything random (scene, demonstrator, sensors, clocks).
        bag_dir: the episode's bag directory (must not exist yet).
        camera: render and record the fisheye camera (False: no camera stream, fast).
        camera_size: (width, height) of the camera image, px.
        operator: who demonstrates: their style (:func:`operator_style`) and glove
            calibration follow from the name; None: a style drawn from the seed.
        duration_s: stop after this many simulated seconds even if the task is not
            done (the outcome is judged on what happened); None: until the task is done.
        start_ns: host clock at the episode's start (the session clock); None: a fixed
            epoch (``SIM_EPOCH_NS``).
        config: sensor models; None: ``RigConfig()``.
    Returns:
        an :class:`EpisodeResult`.
    Raises:
        ConfigError: unknown task, bad sizes or durations; RecordingError: ``bag_dir``
        exists already.
    """
    wall0 = time.perf_counter()
    if Path(bag_dir).exists():
        raise RecordingError(Path(bag_dir), "already exists; an episode bag is never overwritten")
    sim = simulate_episode(task_name, seed, camera=camera, camera_size=camera_size, operator=operator,
                           duration_s=duration_s, config=config)
    result = write_episode(sim, bag_dir, start_ns)
    result.wall_s = time.perf_counter() - wall0
    return result


@dataclass
class SimulatedEpisode(EpisodeOutcome):
    """One episode simulated but not yet written (picklable: a worker process makes it,
    the session writes it). Host stamps are relative to a host epoch of 0; the session
    clock is added by :func:`write_episode`."""

    scene: dict[str, Any]
    operator_style: dict[str, Any]
    camera_size: tuple[int, int] | None
    stamps: dict[str, Stamps]
    clocks: dict[str, SensorClock]
    samples: dict[str, list[Sample]]
    record: "_SimRecord"
    wall_s: float = 0.0


def simulate_episode(task_name: str, seed: int, *, camera: bool = True, camera_size: tuple[int, int] = (224, 224),
                     operator: str | None = None, duration_s: float | None = None,
                     config: RigConfig | None = None) -> SimulatedEpisode:
    """The physics and sensor models of :func:`run_episode`, without writing anything
    (same arguments)."""
    wall0 = time.perf_counter()
    cfg = config or RigConfig()
    seed = int(seed)
    if duration_s is not None and not duration_s > 0:
        raise ConfigError(f"duration_s must be > 0, got {duration_s}")
    width, height = (int(v) for v in camera_size)
    if camera and (width < 16 or height < 16):
        raise ConfigError(f"camera_size must be at least 16x16 px, got {camera_size}")

    task = _make_task(task_name, _rng(seed, "task"), operator)
    operator = task.operator.name
    dt_ns = int(round(cfg.timestep_s * _NS))
    limit_s = task.duration_s * cfg.max_duration_factor if duration_s is None else float(duration_s)
    n_max = int(math.ceil(limit_s * _NS / dt_ns))

    streams = [s for s in STREAM_NAMES if camera or s != "camera"]
    clocks = {s: SensorClock(cfg.clocks[s], _rng(seed, f"clock:{s}"), 0) for s in streams}
    # Sample schedules on the physics grid for the longest the episode can last; the
    # stamps (and drops) are drawn up front so that a frame that will be lost is never
    # rendered. Schedules start after the first step (a sample sees a stepped world).
    stamps = {}
    for s in streams:
        t = clocks[s].sample_times((n_max + 1) * dt_ns, STREAMS[s].period_ns, dt_ns)
        stamps[s] = clocks[s].stamp(t[t >= dt_ns])

    intr = FisheyeIntrinsics.equidistant(width, height) if camera else None
    client = world.connect(cfg.timestep_s)
    try:
        hand = HumanHand(client, HandParams())
        task.build(client, hand)
        start = _start_poses(hand)
        # The board has been powered for its clock's uptime (warm-up mostly behind it).
        board = TactileSensorModel(cfg.tactile, _rng(seed, "tactile"), t0_ns=-clocks["tactile"].device_epoch_ns)
        cam = FisheyeCamera(intr) if camera else None
        sim = _simulate(client, task, hand, board, cam, stamps, n_max, dt_ns, cfg.jpeg_quality)
        success, reason = task.outcome()
    finally:
        world.disconnect(client)

    # Keep what happened before the episode ended.
    stamps = {s: _truncate(st, sim.end_ns) for s, st in stamps.items()}
    glove_model = GloveModel(cfg.glove, GloveCalibration.for_operator(operator), _rng(seed, "glove"))
    ergo, _held = glove_model.measure(np.array(sim.glove_q).reshape(-1, 20), stamps["glove"].t_true_ns)
    odo = T265Model(cfg.t265, _rng(seed, "pose")).measure(
        np.array(sim.pose_pos).reshape(-1, 3), np.array(sim.pose_quat).reshape(-1, 4), stamps["pose"].t_true_ns)
    from dexvitac_lib import __version__

    scene = {**task.scene(), "start": _jsonable(start), "library_version": __version__,
             "pybullet_api_version": int(p.getAPIVersion())}
    return SimulatedEpisode(
        task=task_name, seed=seed, operator=operator, success=bool(success), reason=str(reason),
        hidden=_jsonable(task.hidden), scene=_jsonable(scene), operator_style=asdict(task.operator),
        camera_size=(width, height) if camera else None, stamps=stamps, clocks=clocks,
        samples=_samples(stamps, sim, ergo, odo), record=sim, wall_s=time.perf_counter() - wall0)


def write_episode(sim: SimulatedEpisode, bag_dir: str | Path, start_ns: int | None = None) -> EpisodeResult:
    """Record a :class:`SimulatedEpisode` into ``bag_dir`` (which must not exist) with the
    host clock at ``start_ns`` at its start (None: ``SIM_EPOCH_NS``)."""
    bag_dir = Path(bag_dir)
    if bag_dir.exists():
        raise RecordingError(bag_dir, "already exists; an episode bag is never overwritten")
    host_epoch = SIM_EPOCH_NS if start_ns is None else int(start_ns)
    stamps = {s: Stamps(st.t_true_ns, st.host_ns + host_epoch, st.device_ns, st.dropped) for s, st in sim.stamps.items()}
    for c in sim.clocks.values():
        c.host_epoch_ns = host_epoch
    streams = list(stamps)
    samples = {s: [replace(x, host_ns=x.host_ns + host_epoch) for x in sim.samples[s]] for s in streams}
    intr = FisheyeIntrinsics.equidistant(*sim.camera_size) if sim.camera_size else None
    stats = record.record_offline([_SampleList(s, samples[s]) for s in streams], bag_dir, intr)
    _write_truth(bag_dir, stamps, sim.record)
    outcome = {f.name: getattr(sim, f.name) for f in fields(EpisodeOutcome)}
    result = EpisodeResult(
        **outcome, duration_s=sim.record.end_ns / _NS,
        counts={s: int(stats.counts.get(s, 0)) for s in streams},
        dropped={s: int(stamps[s].dropped.sum()) for s in streams}, bag_dir=bag_dir, wall_s=sim.wall_s)
    _write_sidecar(bag_dir, result, sim)
    return result


# --------------------------------------------------------------------------- internals
@dataclass
class _SimRecord:
    """What the physics loop sampled (true values, in schedule order)."""

    end_ns: int = 0
    glove_q: list = field(default_factory=list)  # (20,) rad per glove sample
    pose_pos: list = field(default_factory=list)  # (3,) m per pose sample
    pose_quat: list = field(default_factory=list)  # (4,) xyzw
    tactile_frames: list = field(default_factory=list)  # TactileFrame per *kept* frame
    tactile_truth: list = field(default_factory=list)  # (5,8,16) mean true force per kept frame
    tactile_contact: list = field(default_factory=list)  # (5,) bool per kept frame
    jpegs: list = field(default_factory=list)  # bytes per *kept* camera frame


def _simulate(client: int, task, hand: HumanHand, board: TactileSensorModel, cam, stamps: dict[str, Stamps],
              n_max: int, dt_ns: int, jpeg_quality: int) -> _SimRecord:
    """Step the world at 1 kHz, playing the demonstrator and sampling the sensors."""
    out = _SimRecord()
    # each stream's sample times as Python ints, and the time of its next sample (-1: none left)
    due = {s: st.t_true_ns.tolist() for s, st in stamps.items()}
    nxt = {s: 0 for s in stamps}
    next_t = {s: due[s][0] if due.get(s) else -1 for s in STREAM_NAMES}
    touch = np.zeros(len(hand.pad_link))
    acc_force = np.zeros((len(hand.pad_link),) + board.bias_counts.shape[1:])
    acc_n = 0
    acc_contact = np.zeros(len(hand.pad_link), bool)
    # the forces every step; where they land on the taxels (the ray casts) refreshed every
    # 4 ms or at once when what touches a pad changes (a press moves < 0.1 mm in 4 ms)
    pads = HandPads(client, hand, refresh_every=4)

    def advance(s: str) -> int:
        """Index of stream ``s``'s sample due now; moves its next sample on."""
        i = nxt[s]
        nxt[s] = i + 1
        next_t[s] = due[s][i + 1] if i + 1 < len(due[s]) else -1
        return i

    for k in range(1, n_max + 1):
        cmd = task.command((k - 1) * dt_ns / _NS, hand, touch)
        hand.set_wrist_pose(cmd.wrist_pos, cmd.wrist_quat)
        hand.set_joint_targets(cmd.joints)
        p.stepSimulation(physicsClientId=client)
        t_ns = k * dt_ns
        t_s = t_ns / _NS
        task.on_step(client, t_s)

        force = pads.pressure()
        touch = pads.totals  # what the person feels: the true normal force (tactile.hand_touch)
        board.sample(force, t_ns)
        acc_force += force
        acc_n += 1
        acc_contact |= touch > 0
        if next_t["tactile"] == t_ns:
            i = advance("tactile")
            frame = board.frame(device_ns=int(stamps["tactile"].device_ns[i]))
            if not stamps["tactile"].dropped[i]:
                out.tactile_frames.append(frame)
                out.tactile_truth.append((acc_force / acc_n).astype(np.float32))
                out.tactile_contact.append(acc_contact.copy())
            acc_force[:] = 0.0
            acc_n = 0
            acc_contact[:] = False
        if next_t["glove"] == t_ns:
            advance("glove")
            out.glove_q.append(hand.joint_angles())
        if next_t["pose"] == t_ns:
            advance("pose")
            pos, quat = hand.t265_mount_pose()
            out.pose_pos.append(pos)
            out.pose_quat.append(quat)
        if next_t["camera"] == t_ns:
            if not stamps["camera"].dropped[advance("camera")]:
                out.jpegs.append(_jpeg(cam.render(client, *hand.camera_mount_pose()), jpeg_quality))
        out.end_ns = t_ns
        if task.done(t_s):
            break
    return out


def _samples(stamps: dict[str, Stamps], sim: _SimRecord, ergo: np.ndarray, odo) -> dict[str, list[Sample]]:
    """The messages that reach the host, per stream, as recorder Samples."""
    out: dict[str, list[Sample]] = {s: [] for s in stamps}

    def add(stream: str, i: int, data: dict) -> None:
        st = stamps[stream]
        out[stream].append(Sample(stream, int(st.host_ns[i]), int(st.device_ns[i]), data))

    for i, fr in zip(stamps["tactile"].kept, sim.tactile_frames):
        add("tactile", i, {"raw": fr.raw, "force": fr.force, "seq": np.uint32(fr.seq),
                           "n_samples": np.uint16(fr.n_samples)})
    for i in stamps["glove"].kept:
        add("glove", i, {"ergonomics": ergo[i]})
    for i in stamps["pose"].kept:
        add("pose", i, {"position": odo.position[i], "orientation": odo.orientation[i],
                        "linear_velocity": odo.linear_velocity[i], "angular_velocity": odo.angular_velocity[i],
                        "confidence": np.uint8(odo.confidence[i])})
    if "camera" in stamps:
        for i, jpeg in zip(stamps["camera"].kept, sim.jpegs):
            add("camera", i, {"jpeg": jpeg})
    return out


def _truncate(st: Stamps, end_ns: int) -> Stamps:
    """The stamps of the samples taken by ``end_ns``."""
    n = int(np.searchsorted(st.t_true_ns, end_ns, side="right"))
    return Stamps(st.t_true_ns[:n], st.host_ns[:n], st.device_ns[:n], st.dropped[:n])


def _write_truth(bag_dir: Path, stamps: dict[str, Stamps], sim: _SimRecord) -> None:
    """truth.parquet (one row per recorded message) and tactile_truth.npz."""
    parts = []
    for s in STREAM_NAMES:
        if s not in stamps:
            continue
        kept = stamps[s].kept
        parts.append(pd.DataFrame({"stream": s, "index": np.arange(kept.size, dtype=np.int64),
                                   "t_true_ns": stamps[s].t_true_ns[kept], "t_stamp_ns": stamps[s].host_ns[kept]}))
    truth.write_truth(bag_dir, pd.concat(parts, ignore_index=True))
    n = len(sim.tactile_truth)
    force = np.array(sim.tactile_truth).reshape((n,) + STREAMS["tactile"].fields["force"].shape)
    contact = np.array(sim.tactile_contact, bool).reshape(n, -1)
    truth.write_tactile_truth(bag_dir, force, contact)


def _jsonable(obj):
    """JSON-safe copy (numpy scalars and arrays to Python)."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _start_poses(hand: HumanHand) -> dict[str, Any]:
    """The hand's start (wrist pose, joints) and the T265 mount's, world frame."""
    wp, wq = hand.wrist_pose()
    tp, tq = hand.t265_mount_pose()
    return {"hand": {"wrist_pos": wp, "wrist_quat": wq, "joints": hand.joint_angles()},
            "t265": {"pos": tp, "quat": tq}}


def scene_from_episode(bag_dir_or_sidecar: str | Path | dict) -> dict[str, Any]:
    """The scene recorded in an episode's ``sim_episode.json`` (a folder, the file, or
    the loaded dict): ``Task.scene()`` plus ``start`` (hand and T265 start poses) and the
    versions that made it. Raises RecordingError if the sidecar has no scene (recorded
    before scenes were written) or cannot be read."""
    if isinstance(bag_dir_or_sidecar, dict):
        doc, where = bag_dir_or_sidecar, Path(SIDECAR_FILE)
    else:
        where = Path(bag_dir_or_sidecar)
        where = where / SIDECAR_FILE if where.is_dir() else where
        try:
            doc = json.loads(where.read_text())
        except (OSError, ValueError) as exc:
            raise RecordingError(where, f"no readable simulated-episode sidecar ({exc.__class__.__name__})") from None
    scene = doc.get("scene")
    if not isinstance(scene, dict):
        raise RecordingError(where, "has no 'scene' (recorded by an older rig): re-record the episode")
    return scene


def rebuild_scene(sim_episode: str | Path | dict, client: int, hand=None, *, blind: bool = False):
    """Build an episode's recorded scene into ``client``, from the recorded values alone
    (no random draws): the Task (hidden parameters, object placements, operator) is
    returned built; with ``hand`` the demonstrator is planned too and the hand is put at
    the recorded start pose.

    Args:
        sim_episode: an episode folder, its ``sim_episode.json``, the loaded sidecar or
            its ``scene`` dict.
        client: a PyBullet client from :func:`world.connect`.
        hand: a HumanHand in ``client`` (None: the scene only, e.g. for a robot).
        blind: build the blind demonstrator (see ``Task``).
    """
    from dexvitac_lib.sim.tasks.base import Task

    scene = sim_episode if isinstance(sim_episode, dict) and "objects" in sim_episode \
        else scene_from_episode(sim_episode)
    task = Task.from_scene(scene, blind=blind)
    task.build(client, hand)
    if hand is not None and "start" in scene:
        h = scene["start"]["hand"]
        hand.reset(pos=h["wrist_pos"], quat=h["wrist_quat"], q=h["joints"])
    return task


def _write_sidecar(bag_dir: Path, result: EpisodeResult, sim: SimulatedEpisode) -> None:
    """sim_episode.json: what generated the episode (with the scene, enough to rebuild it
    without re-drawing), and the clocks' true parameters."""
    clocks, camera_size = sim.clocks, sim.camera_size
    doc = {
        "scene": sim.scene,
        "simulated": True,
        "task": result.task, "seed": result.seed, "operator": result.operator,
        "operator_style": sim.operator_style,
        "success": result.success, "reason": result.reason, "hidden": result.hidden,
        "duration_s": result.duration_s, "counts": result.counts, "dropped": result.dropped,
        "camera_size": list(camera_size) if camera_size else None,
        "clocks": {s: {"latency_ns": c.latency_ns, "device_epoch_ns": c.device_epoch_ns,
                       "host_epoch_ns": c.host_epoch_ns, "drift_ppm": c.config.drift_ppm,
                       "jitter_ns": c.config.jitter_ns, "drop_prob": c.config.drop_prob}
                   for s, c in clocks.items()},
    }
    (bag_dir / SIDECAR_FILE).write_text(json.dumps(_jsonable(doc), indent=1, sort_keys=True) + "\n")
