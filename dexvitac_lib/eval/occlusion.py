"""Fig. 9 stand-in: glove joint trajectories vs a vision-based hand tracker under
hand-object occlusion during a fruit grasp.

**This is a simulated stand-in, not a real tracker.** No vision hand tracker runs offline
from the packages of this environment (RTMPose needs mmpose / onnx weights, MediaPipe
Hands its own wheel and model files; neither is installed or downloadable at run time).
Instead:

1. The fruit demonstration of a recorded episode is re-simulated in its own scene (its
   ``sim_episode.json``: task, seed, operator; the rig's constructors), the scripted
   demonstrator driving the human hand at 1 kHz and feeling the true pad forces, as the
   rig does (the glove, camera and tactile sensor models are not needed for this).
2. At 60 Hz, 4 keypoints per finger (MCP, PIP, DIP, tip; thumb: CMC, MCP, IP, tip: the
   hand model's link frames) are taken in the world, and each is tested for visibility
   from a camera by ray casting in the scene, for two viewpoints: the rig's fisheye
   (``HumanHand.camera_mount_pose``: below and behind the wrist, looking along the
   palmar side of the hand) and two fixed cameras (``FIXED_CAMERAS_M``: a head view from
   above and behind, a third-person view from across the table). A keypoint (a joint centre,
   inside the finger's capsules) is visible when the first surface the ray from the camera
   hits belongs to the links meeting at that joint (its own, its parent's - and for a
   knuckle the palm - or its child's),
   and occluded when it is anything else: an object, or another part of the hand
   (self-occlusion). The tracker stand-in runs on the viewpoint of
   ``OcclusionConfig.viewpoint``; the study reports every viewpoint's occluded share.
3. The tracker stand-in: each keypoint's 3-D estimate = truth + white jitter, per axis
   ``SIGMA_VISIBLE_M`` when visible and ``SIGMA_OCCLUDED_M`` when occluded, plus, while
   occluded, a piecewise-constant offset (per axis ``SIGMA_JUMP_M``) redrawn at
   ``JUMP_RATE_HZ`` (a detector that latches onto a wrong hypothesis and jumps: the
   "step-like mutations" of the paper's Fig. 9). Magnitudes, from published monocular
   RGB hand-pose benchmarks: unoccluded hands reach ~6-7 mm mean 3-D error (FreiHAND
   PA-MPJPE, e.g. METRO 6.7 mm, Lin et al. CVPR 2021): per-axis 4 mm gives a mean norm of
   1.6 x 4 = 6.4 mm; under hand-object occlusion DexYCB reports mean errors of ~13-18 mm
   over all keypoints, visible ones included (Chao et al., CVPR 2021, Table 5): we give
   occluded keypoints per-axis 10 mm jitter and 10 mm offsets (mean norm ~23 mm).
   These are modelling assumptions, stated as such.
4. Joint angles from keypoints: the flexion at a joint is the angle between the two
   segments meeting there; the same function on the true keypoints gives the truth.
   The glove curve is the glove sensor model (:class:`~dexvitac_lib.sim.sensors.GloveModel`,
   the rig's noise, drift and dropouts, the operator's calibration inverted) on the true
   joint angles.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dexvitac_lib.io.streams import FINGERS

FIXED_CAMERAS_M = {"head": (-0.15, 0.0, 0.55), "front": (0.75, 0.25, 0.30)}
"""Fixed viewpoints (world, m): ``head`` ~40 cm behind and ~55 cm above the table's near
part (a seated person's eyes, or a head-mounted camera); ``front`` a third-person camera
across the table, level with the hand's workspace."""
VIEWPOINTS = ("fisheye", "front", "head")
FISHEYE_FOV_DEG = 177.0  # GoPro Max Lens Mod 2.0 (the paper)
SIGMA_VISIBLE_M = 0.004
SIGMA_OCCLUDED_M = 0.010
SIGMA_JUMP_M = 0.010
JUMP_RATE_HZ = 2.0
FPS = 60

# per finger: the links whose frames are the keypoints, proximal to distal
_CHAIN = {"thumb": ("thumb_metacarpal", "thumb_proximal", "thumb_distal", "thumb_pad"),
          **{f: (f"{f}_proximal", f"{f}_middle", f"{f}_distal", f"{f}_pad") for f in FINGERS if f != "thumb"}}
JOINTS = {"thumb": "thumb_mcp", "index": "index_pip", "middle": "middle_pip", "ring": "ring_pip", "little": "little_pip"}
"""The representative joint per finger (Fig. 9: one curve per finger): its flexion is the
angle at the chain's second keypoint."""


@dataclass(frozen=True)
class OcclusionConfig:
    """duration_s: simulated seconds from the start of the demonstration; seed: the
    tracker stand-in's noise; viewpoint: the tracker's camera ("fisheye": the rig's
    own, the default; "front", "head": fixed cameras)."""

    duration_s: float = 6.0
    seed: int = 0
    viewpoint: str = "fisheye"

    def __post_init__(self) -> None:
        from dexvitac_lib.errors import ConfigError

        if self.viewpoint not in VIEWPOINTS:
            raise ConfigError(f"OcclusionConfig.viewpoint must be one of {VIEWPOINTS}, got {self.viewpoint!r}")
        if not self.duration_s > 0:
            raise ConfigError(f"OcclusionConfig.duration_s must be > 0, got {self.duration_s}")


def flexion(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Flexion (rad) at b of the chain a-b-c: 0 when straight. Shapes (..., 3) -> (...)."""
    u, v = b - a, c - b
    cos = np.sum(u * v, -1) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-12)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def simulate_keypoints(bag_dir: str | Path, cfg: OcclusionConfig = OcclusionConfig()) -> dict[str, Any]:
    """Re-simulate an episode's demonstration; at 60 Hz: ``t_s`` (T,), ``keypoints``
    (T, 5, 4, 3) m world, ``visible`` {viewpoint: (T, 5, 4) bool}, ``q`` (T, 20) rad true
    joint angles."""
    import pybullet as p

    from dexvitac_lib.sim import world
    from dexvitac_lib.bodies.human_hand import HandParams, HumanHand
    from dexvitac_lib.sim.replay import episode_task, load_sim_episode
    from dexvitac_lib.sim.tactile import hand_pressure

    meta = load_sim_episode(bag_dir)
    task = episode_task(meta, Path(bag_dir) / "sim_episode.json")
    client = world.connect()
    try:
        hand = HumanHand(client, HandParams())
        task.build(client, hand)
        names = {p.getJointInfo(hand.body, j, physicsClientId=client)[12].decode(): j
                 for j in range(p.getNumJoints(hand.body, physicsClientId=client))}
        links = [[names[n] for n in _CHAIN[f]] for f in FINGERS]
        parent = {j: p.getJointInfo(hand.body, j, physicsClientId=client)[16] for j in names.values()}
        # the links that meet at a keypoint: its own, its parent and grandparent (a finger's MCP
        # sits at the palm's edge) and its children
        near = [{l, parent[l], parent.get(parent[l], -1), *(c for c, pa in parent.items() if pa == l)}
                for chain in links for l in chain]
        dt = world.timestep(client)
        n = int(round(min(cfg.duration_s, task.duration_s) / dt))
        touch = np.zeros(len(FINGERS))
        t_out, kp_out, q_out = [], [], []
        vis_out: dict[str, list[np.ndarray]] = {v: [] for v in VIEWPOINTS}
        frame = 0
        for k in range(1, n + 1):
            cmd = task.command((k - 1) * dt, hand, touch)
            hand.set_wrist_pose(cmd.wrist_pos, cmd.wrist_quat)
            hand.set_joint_targets(cmd.joints)
            p.stepSimulation(physicsClientId=client)
            task.on_step(client, k * dt)
            touch = hand_pressure(client, hand).sum(axis=(1, 2))
            if int(k * dt * FPS + 1e-9) <= frame:
                continue
            frame += 1
            kp = np.array([[hand.link_pose(l)[0] for l in chain] for chain in links])  # (5, 4, 3)
            flat = kp.reshape(-1, 3)
            fish_pos, fish_quat = hand.camera_mount_pose()
            cams = {**{v: np.asarray(c) for v, c in FIXED_CAMERAS_M.items()}, "fisheye": fish_pos}
            for view, cam in cams.items():
                hits = p.rayTestBatch([cam.tolist()] * len(flat), flat.tolist(), physicsClientId=client)
                vis = np.array([h[0] < 0 or (h[0] == hand.body and h[1] in near[i]) for i, h in enumerate(hits)])
                if view == "fisheye":  # and inside the lens's field of view
                    axis = np.asarray(p.getMatrixFromQuaternion(fish_quat)).reshape(3, 3)[:, 2]
                    ray = (flat - fish_pos) / np.linalg.norm(flat - fish_pos, axis=1, keepdims=True)
                    vis &= np.degrees(np.arccos(np.clip(ray @ axis, -1, 1))) <= FISHEYE_FOV_DEG / 2
                vis_out[view].append(vis.reshape(kp.shape[:2]))
            t_out.append(k * dt)
            kp_out.append(kp)
            q_out.append(hand.joint_angles())
    finally:
        world.disconnect(client)
    return {"t_s": np.asarray(t_out), "keypoints": np.asarray(kp_out),
            "visible": {v: np.asarray(x) for v, x in vis_out.items()},
            "q": np.asarray(q_out), "episode": Path(bag_dir).name, "operator": meta["operator"]}


def tracker_standin(keypoints: np.ndarray, visible: np.ndarray, seed: int = 0) -> np.ndarray:
    """The monocular tracker's error model (module doc, item 3) applied to true keypoints
    (T, 5, 4, 3) m with visibility (T, 5, 4): the estimated keypoints, same shape."""
    rng = np.random.default_rng(seed)
    T = keypoints.shape[0]
    sigma = np.where(visible, SIGMA_VISIBLE_M, SIGMA_OCCLUDED_M)[..., None]
    est = keypoints + sigma * rng.standard_normal(keypoints.shape)
    # a piecewise-constant offset per keypoint while it is occluded, redrawn at JUMP_RATE_HZ
    offset = SIGMA_JUMP_M * rng.standard_normal(keypoints.shape[1:])
    for t in range(T):
        redraw = rng.random(keypoints.shape[1:3]) < JUMP_RATE_HZ / FPS
        offset = np.where(redraw[..., None], SIGMA_JUMP_M * rng.standard_normal(keypoints.shape[1:]), offset)
        est[t] += np.where(visible[t][..., None], 0.0, offset)
    return est


def glove_angles(q: np.ndarray, t_s: np.ndarray, operator: str, seed: int = 0) -> np.ndarray:
    """The glove sensor model's reading of the true joint angles (T, 20) rad, mapped back
    to radians with the operator's calibration (what a calibrated glove reports)."""
    from dexvitac_lib.bodies.glove import GloveCalibration
    from dexvitac_lib.sim.sensors import GloveConfig, GloveModel

    cal = GloveCalibration.for_operator(operator)
    ergo, _ = GloveModel(GloveConfig(), cal, np.random.default_rng(seed)).measure(q, (t_s * 1e9).astype(np.int64))
    return np.deg2rad((ergo - np.asarray(cal.offset_deg)) / np.asarray(cal.scale))


def occlusion_study(bag_dir: str | Path, cfg: OcclusionConfig = OcclusionConfig()) -> dict[str, Any]:
    """Fig. 9's data: per finger the representative joint's flexion (rad) over time from
    the truth, the glove model and the tracker stand-in, the joint's visibility, and the
    errors (RMS, and the 95th percentile of the frame-to-frame change: jitter) of glove
    and tracker against the truth."""
    from dexvitac_lib.bodies.human_hand import HUMAN_JOINTS

    sim = simulate_keypoints(bag_dir, cfg)
    kp, vis = sim["keypoints"], sim["visible"][cfg.viewpoint]
    est = tracker_standin(kp, vis, cfg.seed)
    glove = glove_angles(sim["q"], sim["t_s"], sim["operator"], cfg.seed)
    out: dict[str, Any] = {"t_s": sim["t_s"], "episode": sim["episode"], "viewpoint": cfg.viewpoint, "fingers": {},
                           "occluded_share": {v: {f: float((~x[:, i, :3].all(axis=1)).mean()) for i, f in enumerate(FINGERS)}
                                              for v, x in sim["visible"].items()}}
    for i, f in enumerate(FINGERS):
        truth = flexion(kp[:, i, 0], kp[:, i, 1], kp[:, i, 2])
        track = flexion(est[:, i, 0], est[:, i, 1], est[:, i, 2])
        g = glove[:, HUMAN_JOINTS.index(JOINTS[f])]
        occluded = ~vis[:, i, :3].all(axis=1)  # the three keypoints that define the angle
        err = {name: {"rms_deg": float(np.degrees(np.sqrt(np.mean((x - truth) ** 2)))),
                      "step_p95_deg": float(np.degrees(np.percentile(np.abs(np.diff(x)), 95)))}
               for name, x in (("glove", g), ("tracker", track))}
        out["fingers"][f] = {"joint": JOINTS[f], "truth": truth, "glove": g, "tracker": track,
                             "occluded": occluded, "occluded_share": float(occluded.mean()), "errors": err}
    return out


def fig9(study: dict[str, Any]):
    """One panel per finger: truth, glove and tracker stand-in (deg) over time, occluded
    frames shaded."""
    from dexvitac_lib.eval.figures import _plt

    plt = _plt()
    fingers = list(study["fingers"])
    fig, axes = plt.subplots(len(fingers), 1, figsize=(7, 1.3 * len(fingers)), sharex=True)
    t = study["t_s"]
    for ax, f in zip(axes, fingers):
        d = study["fingers"][f]
        ax.fill_between(t, 0, 1, where=d["occluded"], transform=ax.get_xaxis_transform(), color="0.85", lw=0)
        ax.plot(t, np.degrees(d["tracker"]), color="tab:red", lw=0.7, label="vision tracker (stand-in)")
        ax.plot(t, np.degrees(d["glove"]), color="tab:blue", lw=1.0, label="glove (sensor model)")
        ax.plot(t, np.degrees(d["truth"]), "k--", lw=0.6, label="truth")
        ax.set_ylabel(f"{d['joint']}\n(deg)", fontsize=7)
    axes[0].legend(fontsize=6, ncol=3, loc="upper left")
    axes[0].set_title(f"Fig. 9 - SIMULATED stand-in (no real tracker): fruit grasp {study['episode']}, "
                      f"{study['viewpoint']} view; grey = keypoints occluded", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


STUDY_FILE = "occlusion.npz"
SUMMARY_FILE = "occlusion.json"


def save_study(study: dict[str, Any], out_dir: str | Path) -> Path:
    """``out_dir/occlusion.npz`` (the curves, float32 rad, and occlusion flags) and
    ``out_dir/occlusion.json`` (episode, viewpoint, occluded shares, errors)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {"t_s": study["t_s"].astype(np.float32)}
    for f, d in study["fingers"].items():
        for k in ("truth", "glove", "tracker"):
            arrays[f"{f}/{k}"] = np.asarray(d[k], np.float32)
        arrays[f"{f}/occluded"] = np.asarray(d["occluded"], bool)
    np.savez_compressed(out / STUDY_FILE, **arrays)
    summary = {"episode": study["episode"], "viewpoint": study["viewpoint"], "simulated_stand_in": True,
               "occluded_share": study["occluded_share"],
               "joints": {f: d["joint"] for f, d in study["fingers"].items()},
               "errors": {f: d["errors"] for f, d in study["fingers"].items()},
               "tracker_model": {"sigma_visible_m": SIGMA_VISIBLE_M, "sigma_occluded_m": SIGMA_OCCLUDED_M,
                                 "sigma_jump_m": SIGMA_JUMP_M, "jump_rate_hz": JUMP_RATE_HZ}}
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return out


def load_study(out_dir: str | Path) -> dict[str, Any]:
    """What :func:`save_study` wrote, in :func:`occlusion_study`'s layout (for :func:`fig9`)."""
    out = Path(out_dir)
    summary = json.loads((out / SUMMARY_FILE).read_text())
    with np.load(out / STUDY_FILE) as z:
        study = {"t_s": z["t_s"], "episode": summary["episode"], "viewpoint": summary["viewpoint"],
                 "occluded_share": summary["occluded_share"], "fingers": {}}
        for f, joint in summary["joints"].items():
            study["fingers"][f] = {"joint": joint, "errors": summary["errors"][f],
                                   **{k: z[f"{f}/{k}"] for k in ("truth", "glove", "tracker", "occluded")}}
    return study
