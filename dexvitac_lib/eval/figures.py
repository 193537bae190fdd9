"""The evaluation's figures: Fig. 7 (collection efficiency) and Table I (success rates with
their Wilson intervals), each beside the paper's numbers and labelled simulated.

Note on Fig. 7: the simulated demonstrator's scripted durations are set from the paper's
Fig. 7 (``Task.default_duration_s``), varied by operator speed; the simulated seconds per
demo therefore agree with the paper by construction and are not evidence about the
real rig. What the simulation adds is the accounting: the same session index, the same
:func:`~dexvitac_lib.io.session.demos_per_hour`, and the resets between demos.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from dexvitac_lib.figures import _plt
from dexvitac_lib.io.session import Session, demos_per_hour
from dexvitac_lib.eval.paper import (FIG7_DEMOS_PER_HOUR, FIG7_HUMAN, FIG7_MEAN_S, FIG7_S_PER_DEMO, FIG7_TELEOP, TABLE1_PCT)

TASK_ORDER = ("pipetting", "erasing", "insertion", "fruit")


def efficiency_table(session: Session) -> dict[str, dict[str, float]]:
    """Per task and ``all``: episodes, mean s per demo, demos/hour as the paper counts them
    (3600 / mean demo time: collection time only) and demos/hour over the session's wall
    span (resets between demos included)."""
    rates = demos_per_hour(session)
    rows = {t: rates["per_task"][t] for t in TASK_ORDER if t in rates["per_task"]}
    rows["all"] = {"episodes": rates["episodes"], "mean_duration_s": rates["mean_duration_s"],
                   "demo_time_per_hour": rates["demo_time_per_hour"], "demos_per_hour": rates["overall"]}
    return {t: {"episodes": int(r["episodes"]), "s_per_demo": float(r["mean_duration_s"]),
                "demos_per_hour": float(r["demo_time_per_hour"]),
                "demos_per_hour_with_resets": float(r["demos_per_hour"])} for t, r in rows.items()}


def fig7_efficiency(table: Mapping[str, Mapping[str, float]]):
    """Fig. 7: s per demo and demos per hour by task, simulated rig vs the paper (real rig),
    with the paper's human-hand and teleoperation references as lines."""
    plt = _plt()
    tasks = [t for t in (*TASK_ORDER, "all") if t in table]
    x = np.arange(len(tasks))
    paper_s = [FIG7_S_PER_DEMO.get(t, FIG7_MEAN_S) for t in tasks]
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    ax = axes[0]
    ax.bar(x - 0.2, [table[t]["s_per_demo"] for t in tasks], 0.4, label="simulated rig")
    ax.bar(x + 0.2, paper_s, 0.4, label="paper (real rig)")
    ax.axhline(FIG7_HUMAN["s_per_demo"], color="k", ls=":", lw=1, label="paper: human hand")
    ax.set_xticks(x, tasks, fontsize=8)
    ax.set_ylabel("s per demo")
    ax.legend(fontsize=7)
    ax = axes[1]
    ax.bar(x - 0.2, [table[t]["demos_per_hour"] for t in tasks], 0.4, label="simulated: demo time only")
    ax.plot(x - 0.2, [table[t]["demos_per_hour_with_resets"] for t in tasks], "kv", ms=5,
            label="simulated: with resets")
    ax.bar(x + 0.2, [3600.0 / s if t != "all" else FIG7_DEMOS_PER_HOUR for t, s in zip(tasks, paper_s)], 0.4,
           label="paper (3600 / s per demo)")
    ax.axhline(FIG7_HUMAN["demos_per_hour"], color="k", ls=":", lw=1, label="paper: human hand")
    ax.axhline(FIG7_TELEOP["demos_per_hour"], color="tab:red", ls="--", lw=1, label="paper: teleoperation")
    ax.set_xticks(x, tasks, fontsize=8)
    ax.set_ylabel("demos per hour")
    ax.legend(fontsize=6)
    fig.suptitle("Fig. 7 - collection efficiency (SIMULATED rig; scripted durations follow the paper)", fontsize=9)
    fig.tight_layout()
    return fig


def table1_figure(rows: Mapping[str, Mapping[str, Any]], title: str = "Table I (SIMULATED)"):
    """Success rate per task and policy with Wilson 95 % intervals (error bars), the
    paper's numbers as hollow markers. ``rows``: {policy: summary["per_task"]}."""
    plt = _plt()
    policies = list(rows)
    tasks = [t for t in TASK_ORDER if any(t in rows[p] for p in policies)]
    fig, ax = plt.subplots(figsize=(7, 3))
    w = 0.8 / max(len(policies), 1)
    for j, pol in enumerate(policies):
        xs = np.arange(len(tasks)) - 0.4 + w * (j + 0.5)
        r = [rows[pol].get(t) for t in tasks]
        rate = np.array([100 * v["rate"] if v else np.nan for v in r])
        lo = np.array([100 * v["ci95"][0] if v else np.nan for v in r])
        hi = np.array([100 * v["ci95"][1] if v else np.nan for v in r])
        bars = ax.bar(xs, rate, w * 0.9, label=f"{pol} (ours, simulated)")
        ax.errorbar(xs, rate, yerr=[rate - lo, hi - rate], fmt="none", ecolor="k", capsize=2, lw=0.8)
        if pol in TABLE1_PCT:
            ax.plot(xs, [TABLE1_PCT[pol][t] for t in tasks], "o", mfc="none", color=bars[0].get_facecolor(),
                    ms=6, label=f"{pol} (paper)")
    ax.set_xticks(np.arange(len(tasks)), tasks)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig
