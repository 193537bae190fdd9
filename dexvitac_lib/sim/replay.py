"""Open-loop replay of retargeted human demonstrations on the simulated robot.

Each retargeted episode (``retargeted.parquet`` from :mod:`dexvitac_lib.retarget.stage`)
is played back through :class:`~dexvitac_lib.sim.env.RobotEnv` (the one place that builds
robot scenes) in the *same* scene the human demonstrated in: the env rebuilds the task
from the episode's ``sim_episode.json`` (task, seed, operator), so it draws the same
hidden parameters and object poses (checked against the sidecar's ``hidden``). After the
env's tactile tare the robot starts at the first anchor's arm joints and hand actuators;
then each anchor (~60 Hz) is one env step (joint targets interpolated at 1 kHz, no
feedback from the task: open loop), the task's ``on_step`` accumulates its statistics
and ``outcome()`` judges the episode from the physical state alone. Success per task
measures what the embodiment gap costs before any learning.

Two action layouts (``layout``): ``"position"`` (the paper's: pose + hand actuators) and
``"force_target"`` (plus the human's per-pad force from the denoised tactile, held by the
hand's force loop on a grasp and by the arm's admittance on a press). ``controllers`` switches the robot's
low-level mechanisms (force-limited hand servo, arm admittance) for the ablation.

Time: replay time 0 is the first anchor; the human episode started ~one tactile frame
(17 ms) before it.

Measured (``data/replay/replay_ablation.json``, the ``replay`` CLI, commands in its
``provenance``; robot successes of the human's 17 successful demonstrations of data/sample,
inspire_xarm6 with the vendor-URDF thumb, force-limited hand + compliant arm; "plain" =
``RetargetConfig(contact=None)`` with nominal glove calibration, "contact" = the pipeline's
default, contact-aware F_R with its approach pre-shape and per-operator glove calibration):

==========================  =========  =======  =========  =====
retargeting, layout         pipetting  erasing  insertion  fruit
==========================  =========  =======  =========  =====
plain, position             0/5        1/3      0/5        0/4
plain, force_target         3/5        3/3      0/5        0/4
contact, position           0/5        0/3      1/5        0/4
contact, force_target       1/5        1/3      0/5        0/4
==========================  =========  =======  =========  =====

(Before the force-loop review of ``sim.robot``: 1/17, 0/17, 0/17, 0/17 - the drives
chattered at their force limit in free air, and a grasp's force targets summed along the
non-opposed pad normals drove the arm 60 mm off the object.) Failure modes: pipetting -
the squeeze reaches the window but holds it for less than the hidden hold time (bare index
links carry part of the load the pad loop cannot see); insertion - the marker tips over
(90 deg); fruit - dropped on the way or crushed through bare links (8.6 N against 8.2 N);
erasing (contact) - the contact-aware pose misses the board (0-12 % coverage). The thumb
pad can face the index pad only to within ~82 deg of opposed
(``bodies.pinch.pinch_feasibility``). Which link touches the insertion marker first:
``tests/benchmarks/test_bench_insertion_contacts.py``.
"""
from __future__ import annotations

import json
import time
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.parallel import Executor, iter_episodes, map_episodes
from dexvitac_lib.sim import world

SIDECAR_FILE = "sim_episode.json"
RETARGETED_FILE = "retargeted.parquet"
REPLAY_REPORT_FILE = "replay_report.json"
_NS = 1_000_000_000


# ----------------------------------------------------------- the episode's scene ----
def load_sim_episode(bag_dir: str | Path) -> dict[str, Any]:
    """The simulated episode's sidecar (task, seed, operator, hidden, ...).

    Raises:
        RecordingError: no readable ``sim_episode.json`` (not a simulated episode).
    """
    path = Path(bag_dir) / SIDECAR_FILE
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(path, f"no readable simulated-episode sidecar ({exc.__class__.__name__}); "
                                   "replay needs the episode's task, seed and operator") from None
    missing = [k for k in ("task", "seed", "operator", "hidden") if k not in meta]
    if missing:
        raise RecordingError(path, f"sidecar lacks {missing}")
    return meta


def episode_task(meta: dict[str, Any], path: str | Path = SIDECAR_FILE):
    """The episode's Task, drawn from the same seed as when it was recorded: same hidden
    parameters, same object poses. Raises RecordingError if the hidden parameters differ
    from the sidecar's (the task code changed since the recording)."""
    # the rig's own task constructor and seed split, so that the scene is the recorded one
    from dexvitac_lib.sim.rig import _make_task, _rng, _jsonable

    task = _make_task(meta["task"], _rng(int(meta["seed"]), "task"), meta["operator"])
    if _jsonable(task.hidden) != meta["hidden"]:
        raise RecordingError(path, f"the {meta['task']} scene rebuilt from seed {meta['seed']} has hidden "
                                   f"parameters {task.hidden}, the recording {meta['hidden']}")
    return task


def human_start_pose(meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """Where the operator's hand started in the scene (world frame): ``wrist_pos``,
    ``wrist_quat``, ``t265_pos``, ``t265_quat`` (the T265 at the start of the episode,
    i.e. its odometry frame). Rebuilds the scene with the human hand and its
    demonstrator's plan, as the rig did."""
    from dexvitac_lib.bodies.human_hand import HandParams, HumanHand

    task = episode_task(meta)
    client = world.connect()
    try:
        hand = HumanHand(client, HandParams())
        task.build(client, hand)
        wp, wq = hand.wrist_pose()
        tp, tq = hand.t265_mount_pose()
    finally:
        world.disconnect(client)
    return {"wrist_pos": wp, "wrist_quat": wq, "t265_pos": tp, "t265_quat": tq}


def sim_mount_calibration(bag_dir: str | Path, robot, p0: np.ndarray, R0: np.ndarray):
    """The simulated rig's exact arm calibration for one episode, or None for an episode
    without ``sim_episode.json`` (a real recording): the T265's start pose in the scene
    (rebuilt from the sidecar) expressed in the arm base frame of ``sim.robot.ARM_BASE_POSE``.

    Args:
        robot: a RobotConfig. p0 (3,) m, R0 (3, 3): the odometry pose at the first anchor.
    Returns:
        (R_c2b (3, 3), tracker0_pos (3,) m, tracker0_quat (4,) xyzw, source) — the fields of
        ``retarget.stage.ArmCalibration`` — or None.
    """
    from scipy.spatial.transform import Rotation

    from dexvitac_lib.sim.robot import arm_base_pose

    if not (Path(bag_dir) / SIDECAR_FILE).exists():
        return None

    def pose(pos, R) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, pos
        return T

    start = human_start_pose(load_sim_episode(bag_dir))
    bp, bq = arm_base_pose(robot)
    odom = np.linalg.inv(pose(bp, Rotation.from_quat(bq).as_matrix())) @ pose(
        start["t265_pos"], Rotation.from_quat(start["t265_quat"]).as_matrix())
    tracker0 = odom @ pose(p0, R0)
    return (odom[:3, :3], tracker0[:3, 3], Rotation.from_matrix(tracker0[:3, :3]).as_quat(),
            "simulated rig mount (scene rebuilt from sim_episode.json)")


def sim_glove_calibration(bag_dir: str | Path, operator: str):
    """The glove calibration of a simulated episode's operator, fitted from their prompted-pose
    recording (``sim.sensors.prompted_calibration_recording``: the rig's stand-in for the
    per-operator Manus calibration a real set-up records before the demonstrations), or None
    for an episode without ``sim_episode.json`` (a real recording: nominal calibration unless
    the stage is given a calibration file). A provider for ``retarget.stage`` (``glove_calibration=``)."""
    if not (Path(bag_dir) / SIDECAR_FILE).exists():
        return None
    return _fitted_glove_calibration(operator)


@lru_cache(maxsize=64)
def _fitted_glove_calibration(operator: str):
    from dexvitac_lib.bodies.glove import fit_calibration
    from dexvitac_lib.sim.sensors import prompted_calibration_recording

    return fit_calibration(*prompted_calibration_recording(operator))


# ------------------------------------------------------------------- replay ----
def _read_retargeted(path: str | Path) -> tuple[pd.DataFrame, Path]:
    path = Path(path)
    f = path / RETARGETED_FILE if path.is_dir() else path
    try:
        return pd.read_parquet(f), f
    except (OSError, ValueError) as exc:
        raise RecordingError(f, f"retargeted episode unreadable ({exc.__class__.__name__}: {exc})") from None


def _trajectory(df: pd.DataFrame, prefix: str, f: Path) -> np.ndarray:
    cols = [c for c in df.columns if c.startswith(prefix)]
    if not cols:
        raise RecordingError(f, f"no {prefix}* columns")
    if prefix == "arm_j":
        cols.sort(key=lambda c: int(c[len(prefix):]))
    return df[cols].to_numpy(float)


def human_force_targets(denoised: str | Path, n: int) -> np.ndarray:
    """(n, 5) N: the human's per-pad normal force (the denoised taxels' sum per pad) of an
    episode's ``denoised.npz`` (the dir or the file), one row per retargeted anchor."""
    from dexvitac_lib.process.denoise import DENOISED_FILE, read_denoised

    d = Path(denoised)
    d = d.parent if d.name == DENOISED_FILE else d
    force = np.asarray(read_denoised(d)["force"], np.float64).sum(axis=(2, 3))
    if len(force) != n:
        raise RecordingError(d / DENOISED_FILE, f"{len(force)} denoised frames for {n} retargeted anchors")
    return force


def replay_episode(retargeted: str | Path, bag_dir: str | Path, *, robot: str | None = None,
                   duration_s: float | None = None, hand_override: np.ndarray | None = None,
                   camera=None, layout: str = "position", denoised: str | Path | None = None,
                   controllers: dict[str, Any] | None = None, trace: bool = False) -> dict[str, Any]:
    """Replay one retargeted episode open loop in its recorded scene, through
    :class:`~.env.RobotEnv` (the episode's ``sim_episode.json`` rebuilds the scene).

    Each retargeted anchor is one env step: its ``arm_j*`` joints and ``hand_*`` actuators
    (:meth:`~.env.RobotEnv.step_joints`), and with ``layout="force_target"`` the human's
    per-pad force (:func:`human_force_targets`) as the force target.

    Args:
        retargeted: the episode's retarget dir (``retargeted.parquet`` inside) or the file.
        bag_dir: the episode's bag dir (its ``sim_episode.json`` names the scene).
        robot: embodiment (default: the one in ``retarget_report.json`` next to the file).
        duration_s: stop after this long (default: the whole trajectory).
        hand_override: (n_actuators,) rad, hold the hand at this instead of replaying it
            (a control experiment: e.g. an open hand cannot succeed at a grasping task).
        camera: (width, height) px to render the wrist camera each step (slow), or None.
        layout: "position" or "force_target" (needs ``denoised``).
        denoised: the episode's denoise dir (``denoised.npz``), for the force targets.
        controllers: EnvConfig fields ``hand_servo`` / ``admittance`` (None = stiff; left
            out = the EnvConfig defaults) - the ablation's switches.
        trace: also return ``trace``: {"t_s" (T,), "robot_pad_n" (T,5), "robot_wrist_n" (T,) the
            wrist F/T force magnitude (every contact on the hand), "human_pad_n" (T,5)}, N.
    Returns:
        {"episode_id", "task", "robot", "layout", "success", "reason", "human_success",
        "duration_s", "steps" (physics steps), "track_err_deg" (mean |arm joint - target|),
        "peak_pad_n" (5,), "wall_s"[, "trace"]}.
    """
    from dexvitac_lib.sim.env import EnvConfig, RobotEnv

    wall0 = time.perf_counter()
    df, f = _read_retargeted(retargeted)
    meta = load_sim_episode(bag_dir)
    report_path = f.parent / "retarget_report.json"
    info = json.loads(report_path.read_text()) if report_path.exists() else {}
    robot = robot or info.get("robot")
    if robot is None:
        raise ConfigError(f"{f}: robot unknown (no retarget_report.json): pass robot=")
    if len(df) < 2:
        raise RecordingError(f, f"only {len(df)} retargeted frames; need at least 2")
    t = (df["t_anchor_ns"].to_numpy(np.int64) - int(df["t_anchor_ns"].iloc[0])) / _NS
    arm, hand = _trajectory(df, "arm_j", f), _trajectory(df, "hand_", f)
    if hand_override is not None:
        hand = np.broadcast_to(np.asarray(hand_override, float), hand.shape)
    human = None
    if layout == "force_target" or trace:
        if denoised is None:
            if layout == "force_target":
                raise ConfigError(f"{f}: the force_target layout needs the episode's denoised tactile (denoised=)")
        else:
            human = human_force_targets(denoised, len(df))
    n_rows = len(t) if duration_s is None else int(np.searchsorted(t, float(duration_s), side="right"))
    cfg = EnvConfig.from_episode(bag_dir, robot=robot, layout=layout,
                                 camera_size=None if camera is None else tuple(camera), **(controllers or {}))
    env = RobotEnv(cfg)
    try:
        env.reset(options={"q_arm": arm[0], "hand": hand[0]})
        if arm.shape[1] != env._n_arm or hand.shape[1] != len(env.actuators):
            raise RecordingError(f, f"trajectory has {arm.shape[1]} arm / {hand.shape[1]} hand columns; "
                                    f"robot {robot} has {env._n_arm} / {len(env.actuators)}")
        err, peak, rec_t, rec_r, rec_w = 0.0, np.zeros(5), [], [], []
        for k in range(1, max(n_rows, 2)):
            force = human[k] if layout == "force_target" else None
            _, _, _, _, inf = env.step_joints(arm[k], hand[k], force)
            err += float(np.abs(env.platform.arm_angles() - arm[k]).mean())
            peak = np.maximum(peak, inf["pad_force_n"])
            if trace:
                rec_t.append(inf["t_s"])
                rec_r.append(inf["pad_force_n"])
                rec_w.append(float(np.linalg.norm(env.platform.contact_force())))
        success, reason = env.task.outcome()
        steps = int(round(env.t_s / env._dt))
    finally:
        env.close()
    n = max(n_rows - 1, 1)
    out = {"episode_id": info.get("episode_id", f.parent.name), "task": meta["task"], "robot": robot,
           "layout": layout, "success": bool(success), "reason": str(reason),
           "human_success": bool(meta.get("success", False)), "duration_s": round(steps * 1e-3, 3), "steps": steps,
           "track_err_deg": round(float(np.degrees(err / n)), 3), "peak_pad_n": np.round(peak, 3).tolist(),
           "hand_override": hand_override is not None, "wall_s": round(time.perf_counter() - wall0, 2)}
    if trace:
        out["trace"] = {"t_s": np.asarray(rec_t), "robot_pad_n": np.asarray(rec_r), "robot_wrist_n": np.asarray(rec_w),
                        "human_pad_n": None if human is None else human[1:len(rec_t) + 1]}
    return out


def _replay_job(args: tuple) -> dict[str, Any]:
    """One episode (in this or a pool process); never raises, returns a status record."""
    episode_id, task, rt_dir, bag_dir, robot, duration_s, layout, den_dir, controllers, *trace = args
    if not (Path(rt_dir) / RETARGETED_FILE).exists():
        return {"episode_id": episode_id, "task": task, "status": "missing"}
    try:
        res = replay_episode(rt_dir, bag_dir, robot=robot, duration_s=duration_s, layout=layout,
                             denoised=den_dir, controllers=controllers, trace=bool(trace and trace[0]))
        if "trace" in res:  # 10 Hz lists, small enough for a JSON report
            res["trace"] = {k: None if v is None else np.round(v[::6], 3).tolist() for k, v in res["trace"].items()}
        return {"status": "replayed", **res}
    except (RecordingError, ConfigError) as exc:  # reported, never dropped
        return {"episode_id": episode_id, "task": task, "status": "error", "reason": str(exc)}


def _lost(job: tuple, why: str) -> dict[str, Any]:
    """The record of a replay whose worker died on every attempt."""
    return {"episode_id": job[0], "task": job[1], "status": "error", "reason": why}


def replay_session(retarget_root: str | Path, session_dir: str | Path, *, robot: str | None = None,
                   out_dir: str | Path | None = None, duration_s: float | None = None,
                   episodes: Sequence[str] | None = None, workers: int | Executor = 1, progress: bool = True,
                   layout: str = "position", denoised_root: str | Path | None = None,
                   controllers: dict[str, Any] | None = None) -> dict[str, Any]:
    """Replay the retargeted episodes of a session; success per task.

    Args:
        retarget_root: the retarget stage's output root (``<episode_id>/retargeted.parquet``).
        session_dir: the recorded session (bags and sidecars).
        robot: embodiment (default: each episode's retarget report).
        out_dir: where ``replay_report.json`` goes (default ``retarget_root``).
        duration_s: cut every replay at this length (quick checks).
        episodes: episode ids to replay (default: all of the session).
        workers: episodes in parallel (processes; 1 = here) or an Executor.
        layout, controllers: as :func:`replay_episode`.
        denoised_root: ``<episode_id>/denoised.npz`` (default: ``denoised/`` beside
            ``retarget_root``, the processed folder's layout), for the force targets.
    Returns:
        {"episodes": [per-episode results or errors], "per_task": {task: {"episodes",
        "robot_success", "human_success"}}, "robot"}.
    """
    from dexvitac_lib.io.session import load_session

    sess = load_session(session_dir)
    root = Path(retarget_root)
    recs = [r for r in sess.episodes if episodes is None or r.episode_id in set(episodes)]
    den = Path(denoised_root) if denoised_root is not None else root.parent / "denoised"
    jobs = [(r.episode_id, r.task, root / r.episode_id, sess.episode_dir(r), robot, duration_s, layout,
             den / r.episode_id if (den / r.episode_id).is_dir() else None, controllers) for r in recs]
    out = Path(out_dir) if out_dir is not None else root
    results: list[dict[str, Any]] = map_episodes(
        _replay_job, jobs, workers, "replay", progress, inputs=lambda j: j[2:4], outputs=[out], lost=_lost)
    report = {"robot": robot, "layout": layout, "episodes": results, "per_task": success_table(results)}
    out.mkdir(parents=True, exist_ok=True)
    (out / REPLAY_REPORT_FILE).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    return report


def success_table(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per task: replayed episodes, robot successes and the human demonstrations' own
    successes (the recorded outcome), from :func:`replay_episode` results."""
    table: dict[str, dict[str, Any]] = {}
    for r in results:
        if r.get("status", "replayed") != "replayed":
            continue
        row = table.setdefault(r["task"], {"episodes": 0, "robot_success": 0, "human_success": 0})
        row["episodes"] += 1
        row["robot_success"] += int(r["success"])
        row["human_success"] += int(r["human_success"])
    return dict(sorted(table.items()))


def ablation_variants() -> dict[str, tuple[str, dict[str, Any]]]:
    """The replay ablation: name -> (layout, controllers). ``stiff`` is the platform
    before this work (stiff hand servo and arm); then each mechanism alone, both, and
    both with force-target actions."""
    from dexvitac_lib.sim.robot import AdmittanceConfig, HandServoConfig

    fl, adm = HandServoConfig(), AdmittanceConfig()
    return {
        "stiff": ("position", {"hand_servo": None, "admittance": None}),
        "force_limit": ("position", {"hand_servo": fl, "admittance": None}),
        "admittance": ("position", {"hand_servo": None, "admittance": adm}),
        "force_limit+admittance": ("position", {"hand_servo": fl, "admittance": adm}),
        "force_target": ("force_target", {"hand_servo": fl, "admittance": adm}),
    }


def replay_ablation(processed: str | Path, *, variants: Sequence[str] | None = None,
                    episodes: Sequence[str] | None = None, successful_only: bool = True,
                    duration_s: float | None = None, out_file: str | Path | None = None,
                    traces: Sequence[str] = (), progress: bool = True,
                    workers: int | Executor = 1) -> dict[str, Any]:
    """Replay a processed session's episodes under each ablation variant.

    Args:
        processed: the processed folder (``process.json``, ``retargeted/``, ``denoised/``).
        variants: names of :func:`ablation_variants` (default all).
        episodes: episode ids (default: every episode, or with ``successful_only`` the
            human's successful demonstrations).
        duration_s: cut each replay (quick checks).
        out_file: write the results (JSON) there, rewritten after every episode.
        traces: episode ids whose force traces (:func:`replay_episode`'s, at 10 Hz) are kept.
        workers: replays in parallel (processes; 1 = here) or an Executor.
    Returns:
        {"variants": {name: {"layout", "per_task", "episodes": [...]}}} with per_task as
        :func:`success_table`.
    """
    from tqdm.auto import tqdm

    from dexvitac_lib.process.layout import processed_layout
    from dexvitac_lib.io.session import load_session

    layout = processed_layout(processed)
    sess = load_session(layout.session_dir)
    table = ablation_variants()
    names = list(variants or table)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(f"unknown ablation variants {unknown}; known: {list(table)}")
    recs = [r for r in sess.episodes if (episodes is None or r.episode_id in set(episodes))
            and (not successful_only or episodes is not None or r.outcome == "success")]
    report: dict[str, Any] = {"session": str(layout.session_dir), "variants": {}}
    bar = tqdm(total=len(names) * len(recs), desc="replay ablation", disable=not progress)
    plan = [(name, *table[name]) for name in names for _ in recs]
    jobs = [(r.episode_id, r.task, layout.retargeted / r.episode_id, sess.episode_dir(r), None, duration_s,
             table[name][0], layout.denoised / r.episode_id, table[name][1], r.episode_id in set(traces))
            for name in names for r in recs]
    rows: dict[str, list[dict[str, Any]]] = {}
    results = iter_episodes(_replay_job, jobs, workers, inputs=lambda j: j[2:4], lost=_lost,
                            outputs=[] if out_file is None else [Path(out_file).parent])
    for (name, lay, _), res in zip(plan, results):
        rows.setdefault(name, []).append(res)
        report["variants"][name] = {"layout": lay, "episodes": rows[name], "per_task": success_table(rows[name])}
        if out_file is not None:
            Path(out_file).write_text(json.dumps(report, indent=2, sort_keys=True, default=str) + "\n")
        bar.update(1)
    bar.close()
    return report


def ablation_table(report: dict[str, Any]) -> pd.DataFrame:
    """One row per (variant, task) of a :func:`replay_ablation` report: layout, episodes,
    robot and human successes."""
    rows = []
    for name, v in report["variants"].items():
        for task, row in v["per_task"].items():
            rows.append({"variant": name, "layout": v["layout"], "task": task, **row})
    return pd.DataFrame(rows, columns=["variant", "layout", "task", "episodes", "robot_success", "human_success"])
