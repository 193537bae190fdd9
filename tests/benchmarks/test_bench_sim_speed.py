"""Where an episode's wall time goes: physics steps, the demonstrator, the tactile model
(contact query + ray casts, the board's 1 kHz samples), the cube-map render, JPEG
encoding - and the simulated seconds per wall second, with and without the camera.

Run ``python -m pytest tests/benchmarks/test_bench_sim_speed.py -m benchmarks -s``
(``DEXVITAC_SPEED_TASK`` (a task, a comma list or ``all``), ``DEXVITAC_SPEED_SIZES=0,96,224`` (0: camera
off), ``DEXVITAC_SPEED_SECONDS`` choose the episodes; ``DEXVITAC_SPEED_REPEATS`` runs each this many
times and keeps the least CPU time). To compare with another commit, run this file
with that commit's library (``git worktree add ../before <commit>``; ``PYTHONPATH=../before python
tests/benchmarks/test_bench_sim_speed.py > before.json``; the file only wraps functions both
versions have) and set the two JSON outputs side by side with ``--compare before.json after.json``.

A short warm-up episode per task runs first, untimed: what a process pays once (imports, the
rosbags type store, the pinch-posture search cached on disk) is not an episode's cost.

Times are this process's CPU seconds (``time.process_time``), not wall seconds: on a
shared machine the wall clock mostly measures the other users, while CPU time is what one
episode costs an idle core ("sim s per CPU s" = sim s per wall s on a core of its own).
"""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import pybullet as p
import pytest

PARTS = ("physics step", "demonstrator", "task check", "tactile contacts", "tactile rays", "tactile board",
         "camera render", "camera remap", "jpeg", "bag writing", "loop + sensor models")
TASK_NAMES = ("pipetting", "erasing", "insertion", "fruit")


def episode_breakdown(task: str, seed: int, camera: bool, size: int, seconds: float, repeats: int = 1) -> dict:
    """Run one rig episode of ``seconds`` simulated seconds as it is, for its total CPU time
    (the least of ``repeats`` runs: other users' load only ever adds), then once more with a
    timer around each part (s); the timers cost a few us per call, which lands in "loop +
    sensor models" and is why the timed run's total is longer."""
    from dexvitac_lib.sim import fisheye, rig, tactile, world
    from dexvitac_lib.sim.tasks import TASKS

    plain = math.inf
    for k in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.process_time()
            rig.run_episode(task, seed, Path(tmp) / "ep", camera=camera, camera_size=(size, size), duration_s=seconds)
            plain = min(plain, time.process_time() - t0)
    acc: dict[str, float] = defaultdict(float)
    saved = []

    def wrap(owner, name, part):
        fn = getattr(owner, name)

        def timed(*a, **k):
            t0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[part] += time.process_time() - t0
        saved.append((owner, name, fn))
        setattr(owner, name, timed)

    wrap(p, "stepSimulation", "physics step")
    wrap(p, "rayTestBatch", "tactile rays")
    wrap(p, "getCameraImage", "camera render")
    wrap(rig, "_jpeg", "jpeg")
    wrap(rig.TactileSensorModel, "sample", "tactile board")
    if hasattr(rig, "hand_pressure"):
        wrap(rig, "hand_pressure", "tactile contacts")
    wrap(tactile.HandPads, "pressure", "tactile contacts")
    wrap(fisheye.FisheyeCamera, "render", "camera all")
    wrap(rig, "write_episode", "bag writing")
    cls = TASKS[task]
    wrap(cls, "command", "demonstrator")
    wrap(cls, "on_step", "task check")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.process_time()
            r = rig.run_episode(task, seed, Path(tmp) / "ep", camera=camera, camera_size=(size, size),
                                duration_s=seconds)
            wall = time.process_time() - t0
    finally:
        for owner, name, fn in reversed(saved):
            setattr(owner, name, fn)
    acc["tactile contacts"] -= acc["tactile rays"]
    acc["camera render"] = acc.get("camera render", 0.0)
    acc["camera remap"] = max(acc.pop("camera all", 0.0) - acc["camera render"], 0.0)
    acc["loop + sensor models"] = wall - sum(acc.values())
    client_iters = world.SOLVER_ITERATIONS
    return {"task": task, "camera": camera, "size": size if camera else None, "sim_s": r.duration_s,
            "wall_s": plain, "timed_s": wall, "sim_s_per_wall_s": r.duration_s / plain,
            "solver_iterations": client_iters, "parts_s": dict(acc)}


def run_all(tasks: list[str], seconds: float, sizes: list[int], repeats: int = 1) -> list[dict]:
    """Per task, an untimed warm-up, then one episode per camera size (0: camera off)."""
    from dexvitac_lib.sim import rig

    rows = []
    for task in tasks:
        with tempfile.TemporaryDirectory() as tmp:
            rig.run_episode(task, 3, Path(tmp) / "warm", camera=True, camera_size=(32, 32), duration_s=0.05)
        rows += [episode_breakdown(task, 3, s > 0, s, seconds, repeats) for s in sizes]
    return rows


def _settings() -> tuple[list[str], float, list[int], int]:
    task = os.environ.get("DEXVITAC_SPEED_TASK", "fruit")
    tasks = list(TASK_NAMES) if task == "all" else [t for t in task.split(",") if t]
    sizes = [int(s) for s in os.environ.get("DEXVITAC_SPEED_SIZES", "0,96,224").split(",") if s]
    return (tasks, float(os.environ.get("DEXVITAC_SPEED_SECONDS", "8")), sizes,
            int(os.environ.get("DEXVITAC_SPEED_REPEATS", "1")))


def format_rows(rows: list[dict], before: list[dict] | None = None) -> str:
    out = []
    for i, r in enumerate(rows):
        b = before[i] if before else None
        head = f"{r['task']} camera={'off' if not r['camera'] else r['size']} ({r['sim_s']:.1f} sim s)"
        out.append(head)
        out.append(f"  {'part (CPU s)':<20}" + (f"{'before':>10}" if b else "") + f"{'after' if b else 's':>10}"
                   + ("  speed-up" if b else ""))
        for part in PARTS:
            now = r["parts_s"].get(part, 0.0)
            line = f"  {part:<20}"
            if b:
                was = b["parts_s"].get(part, 0.0)
                line += f"{was:>10.2f}{now:>10.2f}  " + (f"{was / now:5.1f}x" if now > 1e-3 else "   -")
            else:
                line += f"{now:>10.2f}"
            out.append(line)
        timed = "" if "timed_s" not in r else f" (the timed run {r['timed_s']:.2f} s)"
        tail = f"  total CPU {r['wall_s']:.2f} s{timed} = {r['sim_s_per_wall_s']:.2f} sim s per CPU s"
        if b:
            tail = (f"  total CPU {b['wall_s']:.2f} -> {r['wall_s']:.2f} s{timed}; sim s per CPU s "
                    f"{b['sim_s_per_wall_s']:.2f} -> {r['sim_s_per_wall_s']:.2f} "
                    f"({r['sim_s_per_wall_s'] / b['sim_s_per_wall_s']:.1f}x); solver iterations "
                    f"{b['solver_iterations']} -> {r['solver_iterations']}")
        out.append(tail)
    for size in sorted({r["size"] or 0 for r in rows}):  # the slowest task per camera size counts
        pick = [(before[i] if before else None, r) for i, r in enumerate(rows) if (r["size"] or 0) == size]
        b, r = min(pick, key=lambda br: br[1]["sim_s_per_wall_s"])
        was = f" (before: slowest {min(x[0]['sim_s_per_wall_s'] for x in pick):.2f})" if before else ""
        out.append(f"slowest at camera={size or 'off'}: {r['task']} {r['sim_s_per_wall_s']:.2f} sim s per CPU s{was}")
    return "\n".join(out)


@pytest.mark.benchmarks
def test_episode_speed_breakdown():
    rows = run_all(*_settings())
    print("\n" + format_rows(rows))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--compare":  # JSON files, or folders of them (matched by name)
        a, b = Path(sys.argv[2]), Path(sys.argv[3])
        pairs = [(a / f.name, f) for f in sorted(b.glob("*.json"))] if b.is_dir() else [(a, b)]
        for pa, pb in pairs:
            print(format_rows(json.loads(pb.read_text()), json.loads(pa.read_text())))
    else:
        print(json.dumps(run_all(*_settings())))
