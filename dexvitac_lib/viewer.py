"""A Rerun recording of one episode: every stream on one timeline.

:func:`build_recording` logs, on the timeline ``time`` (seconds of host clock since the
episode's first tactile frame):

    camera/fisheye              the fisheye frames (JPEG, as recorded)
    tactile/raw                 heat map of the five pads' raw forces (N), pads side by side
    tactile/total/<finger>      per-pad total force (N)
    glove/<channel>             the 19 stretch/spread angles (deg)
    world/t265/wrist            the T265 wrist pose (T265 axes) and its path
    (with a processed folder)
    tactile/denoised            heat map of the denoised forces at the anchors
    world/robot_base/ee         the retargeted end-effector pose (robot base frame) and its path
    robot/joints/<name>         arm joints and hand actuators (rad)

:func:`view` writes it to an ``.rrd`` file (open with ``rerun file.rrd``) or spawns a
viewer. Requires ``rerun-sdk`` (pinned in the README's environment notes).
"""
from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import FINGERS, STRETCH_SPREAD, stretch_spread

APP_ID = "dexvitac"
_HEAT_GAP = 2  # columns of background between pads in the heat map
HEAT_VMAX_N = 1.0
"""Top of the heat maps' colour scale (N per taxel): a fingertip touch spreads over many
~1 mm taxels, each carrying well under 1 N, far below the pad's 20 N full scale."""


def heatmap(force: np.ndarray, vmax: float = HEAT_VMAX_N) -> np.ndarray:
    """(5,8,16) N -> (8, 5*16 + 4*gap, 3) uint8 RGB (matplotlib's inferno, 0..vmax N)."""
    from matplotlib import colormaps

    f = np.clip(np.nan_to_num(np.asarray(force, np.float64)) / vmax, 0.0, 1.0)
    rgb = (colormaps["inferno"](f)[..., :3] * 255).astype(np.uint8)  # (5,8,16,3)
    gap = np.full((rgb.shape[1], _HEAT_GAP, 3), 40, np.uint8)
    parts: list[np.ndarray] = []
    for i, pad in enumerate(rgb):
        parts += ([gap] if i else []) + [pad]
    return np.concatenate(parts, axis=1)


def _seconds(ns: np.ndarray, t0: int) -> np.ndarray:
    return (np.asarray(ns, np.int64) - t0) / 1e9


def _scalars(rec, rr, path: str, t: np.ndarray, values: np.ndarray) -> None:
    rr.send_columns(path, indexes=[rr.TimeColumn("time", duration=t)],
                    columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)), recording=rec)


def _poses(rec, rr, path: str, t: np.ndarray, pos: np.ndarray, quat_xyzw: np.ndarray, axis_m: float = 0.05) -> None:
    ok = np.isfinite(pos).all(1) & np.isfinite(quat_xyzw).all(1)
    rr.log(path, rr.TransformAxes3D(axis_m), static=True, recording=rec)
    rr.send_columns(path, indexes=[rr.TimeColumn("time", duration=t[ok])],
                    columns=rr.Transform3D.columns(translation=pos[ok], quaternion=quat_xyzw[ok]), recording=rec)
    rr.log(path + "_path", rr.LineStrips3D([pos[ok]]), static=True, recording=rec)


def build_recording(bag_dir: str | Path, processed: str | Path | None = None, episode_id: str | None = None,
                    out: str | Path | None = None, spawn: bool = False):
    """Log one episode into a new ``rerun.RecordingStream`` (saved to ``out`` if given).

    Args:
        bag_dir: the episode's bag directory (raw streams).
        processed: a processed folder (:mod:`dexvitac_lib.pipeline`); adds the denoised
            tactile frames, the end-effector pose and the robot joints of ``episode_id``
            (default: the bag directory's name).
        out: an ``.rrd`` path to stream the recording into. spawn: stream it to a newly
            started Rerun viewer instead (needs a display).
    Returns:
        the RecordingStream. The recording id is derived from the episode id, so the same
        episode gives the same recording id.
    """
    import rerun as rr

    from dexvitac_lib.io import bag

    bag_dir = Path(bag_dir)
    episode_id = episode_id or bag_dir.name
    ep = bag.read_episode(bag_dir)
    if "tactile" not in ep.streams or not len(ep["tactile"]):
        raise RecordingError(bag_dir, "no tactile frames: nothing to anchor the timeline on", stream="tactile")
    t0 = int(ep["tactile"].host_ns[0])
    rid = uuid.uuid5(uuid.NAMESPACE_URL, f"dexvitac:{episode_id}")
    rec = rr.RecordingStream(APP_ID, recording_id=rid, send_properties=False)
    rr.set_log_time_enabled(False, recording=rec)  # wall-clock stamps would make two runs differ
    rr.set_log_tick_enabled(False, recording=rec)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(out))
    elif spawn:
        rec.spawn()
    rr.send_recording_name(episode_id, recording=rec)

    tac = ep["tactile"]
    t_tac = _seconds(tac.host_ns, t0)
    force = np.asarray(tac.fields["force"], np.float32)
    for t, f in zip(t_tac, force):
        rec.set_time("time", duration=float(t))
        rr.log("tactile/raw", rr.Image(heatmap(f)), recording=rec)
    for i, finger in enumerate(FINGERS):
        _scalars(rec, rr, f"tactile/total/{finger}", t_tac, np.nansum(force[:, i], axis=(1, 2)))
    if "camera" in ep.streams and len(ep["camera"]):
        cam = ep["camera"]
        blobs = [bytes(b) for b in cam.fields["jpeg"]]
        rr.send_columns("camera/fisheye", indexes=[rr.TimeColumn("time", duration=_seconds(cam.host_ns, t0))],
                        columns=rr.EncodedImage.columns(blob=blobs, media_type=["image/jpeg"] * len(blobs)), recording=rec)
    if "glove" in ep.streams and len(ep["glove"]):
        g = ep["glove"]
        ss = stretch_spread(np.asarray(g.fields["ergonomics"], np.float64))
        for j, name in enumerate(STRETCH_SPREAD):
            _scalars(rec, rr, f"glove/{name}", _seconds(g.host_ns, t0), ss[:, j])
    if "pose" in ep.streams and len(ep["pose"]):
        p = ep["pose"]
        _poses(rec, rr, "world/t265/wrist", _seconds(p.host_ns, t0), np.asarray(p.fields["position"], np.float64),
               np.asarray(p.fields["orientation"], np.float64))
    if processed is not None:
        _log_processed(rec, rr, Path(processed), episode_id, t0)
    return rec


def _log_processed(rec, rr, processed: Path, episode_id: str, t0: int) -> None:
    import pandas as pd

    from dexvitac_lib.process import denoise
    from dexvitac_lib.dataset.export import EE_COLUMNS, RETARGETED_FILE, check_name
    from dexvitac_lib.process.layout import STAGE_DIRS

    check_name(episode_id, "episode id")
    den_dir = processed / STAGE_DIRS["denoise"] / episode_id
    if (den_dir / denoise.DENOISED_FILE).exists():
        den = denoise.read_denoised(den_dir)
        for t, f in zip(_seconds(den["t_anchor_ns"], t0), den["force"]):
            rec.set_time("time", duration=float(t))
            rr.log("tactile/denoised", rr.Image(heatmap(f)), recording=rec)
    rt_path = processed / STAGE_DIRS["retarget"] / episode_id / RETARGETED_FILE
    if rt_path.exists():
        rt = pd.read_parquet(rt_path)
        t = _seconds(rt["t_anchor_ns"].to_numpy(np.int64), t0)
        ee = rt[list(EE_COLUMNS)].to_numpy(np.float64)
        _poses(rec, rr, "world/robot_base/ee", t, ee[:, :3], ee[:, 3:])
        for c in [c for c in rt.columns if c.startswith(("arm_j", "hand_"))]:  # the robot's own joints
            _scalars(rec, rr, f"robot/joints/{c}", t, rt[c].to_numpy(np.float64))


def resolve_episode(episode: str | Path, processed: str | Path | None) -> tuple[Path, str]:
    """(bag dir, episode id) for a bag directory, or an episode id of a processed folder."""
    path = Path(episode)
    if path.is_dir():
        return path, path.name
    if processed is None:
        raise ConfigError(f"{episode}: not a bag directory (give a bag directory, or an episode id with --processed)")
    from dexvitac_lib.dataset.export import check_name
    from dexvitac_lib.process.layout import processed_layout
    from dexvitac_lib.io.session import load_session

    check_name(str(episode), "episode id")
    session = load_session(processed_layout(processed).session_dir)
    for rec in session.episodes:
        if rec.episode_id == str(episode):
            return session.episode_dir(rec), rec.episode_id
    raise ConfigError(f"episode {episode!r} is not in the session of {processed}")


def view(episode: str | Path, out: str | Path | None = None, processed: str | Path | None = None) -> Any:
    """Build the recording of ``episode`` and save it to ``out`` (an .rrd), or spawn a viewer."""
    bag_dir, episode_id = resolve_episode(episode, processed)
    if out is not None:
        rec = build_recording(bag_dir, processed, episode_id, out=out)
        # Closing the file sink writes the .rrd footer now; a flush alone leaves it to
        # garbage collection, and a reader opening the file before then finds it incomplete.
        rec.flush()
        rec.disconnect()
        return Path(out)
    return build_recording(bag_dir, processed, episode_id, spawn=True)


def plot_item(dataset, i: int, fps: float | None = None):
    """A matplotlib figure of loader item ``i`` (a :class:`~dexvitac_lib.dataset.loader.ChunkDataset`):
    the fisheye frame, the tactile heat map (colour scale 0 .. the frame's largest taxel
    force) and the action chunk (end-effector position change, m, and the robot's hand
    actuators, rad, named from the dataset's features; padded steps shaded), in physical units."""
    import matplotlib.pyplot as plt

    from dexvitac_lib.dataset.export import EE_COLUMNS, IMAGE_KEY

    it = dataset.raw(i)
    fps = fps or dataset.fps
    fig, ax = plt.subplots(1, 3, figsize=(11, 3.0), gridspec_kw={"width_ratios": [1, 1.6, 1.6]})
    if IMAGE_KEY in it:
        ax[0].imshow(it[IMAGE_KEY])
    ax[0].set_title(f"fisheye, episode {int(it['episode_index'])} frame {int(it['frame_index'])}", fontsize=8)
    ax[0].axis("off")
    tac = it["observation.tactile"]
    vmax = max(float(tac.max()), 1e-3)
    ax[1].imshow(heatmap(tac, vmax), aspect="auto", interpolation="nearest")
    ax[1].set_title(f"tactile (denoised, 0-{vmax:.2f} N): " + " | ".join(FINGERS), fontsize=8)
    ax[1].axis("off")
    t = np.arange(len(it["action"])) / fps
    a = it["action"]
    for j, name in enumerate(EE_COLUMNS[:3]):
        ax[2].plot(t, a[:, j] - a[0, j], label=name)
    ax[2].set_ylabel("end effector - start (m)", fontsize=7)
    hand = ax[2].twinx()
    hand_names = dataset.features["action"]["names"][len(EE_COLUMNS):]
    for j, name in enumerate(hand_names):
        hand.plot(t, a[:, len(EE_COLUMNS) + j], lw=0.8, ls="--", label=name.removeprefix("hand_"))
    hand.set_ylabel("hand actuators (rad, dashed)", fontsize=7)
    if it["action_is_pad"].any():
        ax[2].axvspan(t[np.argmax(it["action_is_pad"])], t[-1], color="0.85", label="padding")
    ax[2].set_xlabel("chunk time (s)", fontsize=8)
    ax[2].set_title(f"action chunk, H = {len(t)}", fontsize=8)
    ax[2].legend(fontsize=5, loc="upper left")
    hand.legend(fontsize=5, loc="upper right", ncol=2)
    for axis in (ax[2], hand):
        axis.tick_params(labelsize=7)
    fig.tight_layout()
    return fig
