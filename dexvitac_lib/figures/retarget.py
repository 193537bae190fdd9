"""Figures of notebook 04 (retargeting): small, deterministic matplotlib plots.

Each function takes library objects (arrays, the retargeted table, specs) and returns
the Figure, so a notebook cell is one call.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from dexvitac_lib.bodies.handmodel import HandKinematics, HandSpec
from dexvitac_lib.retarget.human import human_kinematics
from dexvitac_lib.retarget.ik import HUMAN_TO_ROBOT_R
from dexvitac_lib.bodies.human_hand import HandParams


def _plt():
    from dexvitac_lib.figures import _plt as plt  # one backend policy for all figures

    return plt()


def _draw_bones(ax, bones: np.ndarray, color: str) -> None:
    # side view of the hand base frame: z (distal) right, x (palmar) down
    for a, b in bones:
        ax.plot([a[2], b[2]], [-a[0], -b[0]], color=color, lw=1.6, solid_capstyle="round")


def hands_side_by_side(human_q: np.ndarray, robot_a: np.ndarray, spec: HandSpec,
                       human_params: HandParams = HandParams(), targets: np.ndarray | None = None,
                       titles: Sequence[str] | None = None):
    """The human hand (F_H) above the robot hand (F_R) on the same frames, side view.

    Args:
        human_q: (k, 20) human joint angles, rad. robot_a: (k, n_actuators) rad.
        spec: the robot hand. targets: (k, n_fingers, 3) robot-frame fingertip targets
            (the scaled human pads), drawn as crosses on the robot hand.
        titles: one per frame.
    Both hands are drawn in the robot hand base convention (+z distal to the right, palm
    facing down), the human hand rotated by ``ik.HUMAN_TO_ROBOT_R``.
    """
    plt = _plt()
    k = len(human_q)
    fig, axes = plt.subplots(2, k, figsize=(1.9 * k, 3.6), squeeze=False)
    hk, rk = human_kinematics(human_params), HandKinematics(spec)
    for i in range(k):
        bones = hk.segments(human_q[i]) @ HUMAN_TO_ROBOT_R.T
        _draw_bones(axes[0, i], bones, "tab:orange")
        tips = hk.fingertips(human_q[i]) @ HUMAN_TO_ROBOT_R.T
        axes[0, i].plot(tips[:, 2], -tips[:, 0], "o", ms=3, color="tab:red")
        _draw_bones(axes[1, i], rk.segments(rk.joints_from_actuators(robot_a[i])), "tab:blue")
        rt = rk.fingertips(rk.joints_from_actuators(robot_a[i]))
        axes[1, i].plot(rt[:, 2], -rt[:, 0], "o", ms=3, color="navy")
        if targets is not None:
            axes[1, i].plot(targets[i][:, 2], -targets[i][:, 0], "x", ms=4, color="tab:red")
        for ax in axes[:, i]:
            ax.set_xlim(-0.02, 0.24)
            ax.set_ylim(-0.14, 0.04)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        if titles is not None:
            axes[0, i].set_title(titles[i], fontsize=8)
    axes[0, 0].set_ylabel("human (F_H)", fontsize=8)
    axes[1, 0].set_ylabel(f"{spec.name} (F_R)", fontsize=8)
    fig.tight_layout()
    return fig


def fingertip_error(df: pd.DataFrame, title: str = ""):
    """Fingertip error (mm) over an episode, with the glove-held and unreachable frames
    marked."""
    plt = _plt()
    t = (df["t_anchor_ns"].to_numpy(np.int64) - int(df["t_anchor_ns"].iloc[0])) / 1e9
    fig, ax = plt.subplots(figsize=(6.0, 2.2))
    ax.plot(t, df["fingertip_err_mm"], lw=1.0, color="tab:blue", label="mean over fingers")
    top = float(np.nanmax(df["fingertip_err_mm"])) * 1.1 + 1e-3
    for col, color in (("glove_held", "tab:orange"), ("unreachable", "tab:red")):
        on = df[col].to_numpy(bool)
        if on.any():
            ax.fill_between(t, 0, top, where=on, color=color, alpha=0.25, step="mid", label=col.replace("_", " "))
    ax.set_ylim(0, top)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("fingertip error (mm)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def calibration_strokes(strokes: Mapping[str, np.ndarray], R_c2b: np.ndarray):
    """The three calibration strokes in the T265 frame (left) and mapped into the robot
    base frame by the solved R_c2b (right): they should run along base +x, +y, +z."""
    plt = _plt()
    fig = plt.figure(figsize=(6.0, 2.8))
    colors = {"x": "tab:red", "y": "tab:green", "z": "tab:blue"}
    for k, (frame, R) in enumerate((("T265 frame {cam}", np.eye(3)), ("robot base {base} = R_c2b {cam}", R_c2b))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        for a, pts in strokes.items():
            q = (np.asarray(pts) - np.asarray(strokes["x"])[0]) @ np.asarray(R).T
            ax.plot(q[:, 0], q[:, 1], q[:, 2], color=colors[a], lw=1.2, label=f"stroke +{a}")
        ax.set_title(frame, fontsize=8)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x", fontsize=7)
        ax.set_ylabel("y", fontsize=7)
        ax.set_zlabel("z", fontsize=7)
    ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    return fig


def embodiments(tables: Mapping[str, pd.DataFrame], base_offsets: Mapping[str, np.ndarray] | None = None):
    """One episode retargeted to several robots: end-effector paths (world frame when
    ``base_offsets`` {robot: arm base position} are given), arm joints and hand
    actuators over time."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(9.0, 2.6))
    for k, (name, df) in enumerate(tables.items()):
        ls = ("-", "--", ":", "-.")[k % 4]  # robots sharing an arm draw the same path
        t = (df["t_anchor_ns"].to_numpy(np.int64) - int(df["t_anchor_ns"].iloc[0])) / 1e9
        ee = df[["ee_x", "ee_y", "ee_z"]].to_numpy() + (0 if base_offsets is None else base_offsets[name])
        arm = [c for c in df.columns if c.startswith("arm_j")]
        hand = [c for c in df.columns if c.startswith("hand_")]
        # one legend entry per robot, with its channel counts (the panels draw every channel)
        axes[0].plot(ee[:, 0], ee[:, 2], lw=1.2, ls=ls, label=f"{name}: {len(arm)} arm joints, {len(hand)} hand actuators")
        color = axes[0].lines[-1].get_color()
        axes[1].plot(t, df[arm].to_numpy(), lw=0.8, ls=ls, color=color)
        axes[2].plot(t, df[hand].to_numpy(), lw=0.8, ls=ls, color=color)
    axes[0].set_xlabel("x (m)")
    axes[0].set_ylabel("z (m)")
    axes[0].set_title("flange path" + (" (world)" if base_offsets is not None else " (arm base)"), fontsize=8)
    axes[0].set_aspect("equal", adjustable="datalim")
    axes[1].set_title("arm joints (rad)", fontsize=8)
    axes[2].set_title("hand actuators, all channels (rad)", fontsize=8)
    for ax in axes[1:]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    return fig


def episode_hands(aligned, bag_dir, retargeted: pd.DataFrame, robot: str, n_frames: int = 5,
                  human_params: HandParams = HandParams()):
    """:func:`hands_side_by_side` on ``n_frames`` evenly spaced anchors of one episode:
    the glove's F_H hand, the robot's F_R hand and its targets."""
    from dexvitac_lib.retarget.human import f_h
    from dexvitac_lib.retarget.ik import human_to_robot_targets
    from dexvitac_lib.bodies.robots import get_robot
    from dexvitac_lib.retarget.stage import glove_at_anchors, hand_columns

    spec = get_robot(robot).hand()
    ergo, _ = glove_at_anchors(aligned, bag_dir)
    human = f_h(ergo, human_params)
    targets = human_to_robot_targets(human.tips, human_params.scale, spec)
    idx = np.linspace(0, len(ergo) - 1, n_frames).round().astype(int)
    t = (retargeted["t_anchor_ns"].to_numpy(np.int64) - int(retargeted["t_anchor_ns"].iloc[0])) / 1e9
    hand = retargeted[list(hand_columns(robot))].to_numpy()
    return hands_side_by_side(human.q[idx], hand[idx], spec, human_params, targets[idx],
                              [f"t = {t[i]:.1f} s" for i in idx])


def replay_success(table: pd.DataFrame):
    """Bars of open-loop replay success per task: one bar per ablation variant (robot)
    beside the human's own success, from ``sim.replay.ablation_table``."""
    plt = _plt()
    tasks = sorted(table["task"].unique())
    variants = list(dict.fromkeys(table["variant"]))
    fig, ax = plt.subplots(figsize=(8.5, 3.2))
    width = 0.8 / (len(variants) + 1)
    for i, v in enumerate(["human", *variants]):
        rows = table[table["variant"] == (variants[0] if v == "human" else v)].set_index("task")
        col = "human_success" if v == "human" else "robot_success"
        frac = [rows.loc[t, col] / rows.loc[t, "episodes"] if t in rows.index else np.nan for t in tasks]
        ax.bar(np.arange(len(tasks)) + (i - len(variants) / 2) * width, frac, width,
               label=v, color="0.3" if v == "human" else None)
    ax.set_xticks(np.arange(len(tasks)), tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    ax.set_title("open-loop replay of the human's demonstrations on inspire_xarm6")
    fig.tight_layout()
    return fig


def replay_force_traces(results: Mapping[str, Mapping]):
    """Human vs robot pad forces over time, one panel per replay (label -> a replay
    result with a ``trace``: thumb..little pad forces in N and the robot's wrist force)."""
    from dexvitac_lib.io.streams import FINGERS

    plt = _plt()
    fig, axes = plt.subplots(len(results), 1, figsize=(8.5, 2.4 * len(results)), sharex=True, squeeze=False)
    for ax, (label, res) in zip(axes[:, 0], results.items()):
        tr = res["trace"]
        t = np.asarray(tr["t_s"])
        human = np.asarray(tr["human_pad_n"]) if tr.get("human_pad_n") is not None else None
        robot = np.asarray(tr["robot_pad_n"])
        for i, f in enumerate(FINGERS):
            line, = ax.plot(t, robot[:, i], lw=1.2, label=f"robot {f}")
            if human is not None:
                ax.plot(t, human[:, i], lw=1.0, ls="--", color=line.get_color(), label=f"human {f}")
        ax.plot(t, np.asarray(tr["robot_wrist_n"]), color="k", lw=0.8, alpha=0.6, label="robot wrist F/T")
        ax.set_ylabel("N")
        ax.set_title(f"{label}: {'success' if res['success'] else 'failure'} - {res['reason']}", fontsize=8)
    axes[0, 0].legend(fontsize=6, ncol=6, loc="upper right")
    axes[-1, 0].set_xlabel("replay time (s)")
    fig.tight_layout()
    return fig
