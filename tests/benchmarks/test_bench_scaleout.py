"""Scale-out on this machine: the local process pool vs a local Ray cluster, 1 and 2 workers.

Run: ``nice -n 10 pytest tests/benchmarks/test_bench_scaleout.py -m benchmarks -s``
(needs ``pip install -r requirements-ray.txt``; skipped without Ray).

In one run, for each executor (local pool of 1 and 2 processes; a local Ray cluster of 2 CPUs
with 1 and 2 tasks in flight, i.e. 1 and 2 Ray workers busy):
- ``process``: align + denoise + retarget of ``EPISODES`` episodes of data/sample (one
  per task first), as episodes/hour;
- ``evaluate``: ``ROLLOUTS`` short closed-loop rollouts (``ROLLOUT_S`` simulated seconds,
  80 px camera) of a tiny untrained ACT policy, as rollouts/hour;
- per-task overhead: ``NOOPS`` empty jobs, wall time per job.
A Ray cluster's start (``ray.init`` plus its first worker processes) is timed apart, and
before the timed runs each executor processes 2 other episodes and runs one short rollout
per worker untimed (its workers import the stages' modules once). The
figures feed the cost model (``parallel.predict_wall_s``, README "Scaling out"); the
outputs of every executor are checked to be the same.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmarks
ray = pytest.importorskip("ray", reason="the Ray backend is optional: pip install -r requirements-ray.txt")

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "data" / "sample"
EPISODES = int(os.environ.get("DEXVITAC_SCALE_EPISODES", "4"))
ROLLOUTS = int(os.environ.get("DEXVITAC_SCALE_ROLLOUTS", "4"))
ROLLOUT_S = 1.0
NOOPS = 200


def tiny_act(trial):
    """The evaluator's factory for the tiny ACT of test_bench_eval (one per rollout)."""
    from test_bench_eval import _TinyACT

    return _TinyACT()


def _subsession(dst: Path, n: int) -> Path:
    """The first ``n`` episodes of data/sample, tasks taking turns, copied (the index refuses links)."""
    doc = json.loads((SAMPLE / "session.json").read_text())
    by_task: dict[str, list] = {}
    for e in doc["episodes"]:
        by_task.setdefault(e["task"], []).append(e["episode_id"])
    from dexvitac_lib.io.session import subset_session

    subset_session(SAMPLE, dst, [e for group in zip(*by_task.values()) for e in group][:n])
    return dst


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _process(session: Path, out: Path, ex) -> dict[str, float]:
    from dexvitac_lib.process.denoise import denoise_aligned
    from dexvitac_lib.process.sync import align_session
    from dexvitac_lib.retarget.stage import retarget_aligned
    from dexvitac_lib.sim.replay import sim_mount_calibration

    t = {"start": time.perf_counter()}
    align_session(session, out / "aligned", workers=ex, progress=False)
    t["align"] = time.perf_counter()
    denoise_aligned(out / "aligned", out / "denoised", workers=ex, progress=False)
    t["denoise"] = time.perf_counter()
    retarget_aligned(out / "aligned", out / "retargeted", workers=ex, progress=False, calibration=sim_mount_calibration)
    t["retarget"] = time.perf_counter()
    return {"align": t["align"] - t["start"], "denoise": t["denoise"] - t["align"],
            "retarget": t["retarget"] - t["denoise"], "total": t["retarget"] - t["start"]}


def _evaluate(ex, n: int = ROLLOUTS, sim_s: float = ROLLOUT_S) -> tuple[float, list]:
    from dexvitac_lib.eval.evaluate import Job, PolicySource, run_jobs
    from dexvitac_lib.eval.rollout import RolloutConfig, Trial
    from dexvitac_lib.sim.tasks import TASKS
    from test_bench_eval import CAMERA

    source = PolicySource(f"{__name__}:tiny_act")
    rc = RolloutConfig(camera_size=CAMERA, max_duration_s=sim_s)
    jobs = [Job(source, Trial(i, t, 2_000_000 + i), rc) for i, t in zip(range(n), list(TASKS) * n)]
    t0 = time.perf_counter()
    recs = run_jobs(jobs, ex, progress=False)
    wall = time.perf_counter() - t0
    assert [r["status"] for r in recs] == ["ok"] * n, [r.get("error") for r in recs]
    return wall, [(r["seed"], r["steps"], r["success"]) for r in recs]


def _noops(ex) -> float:
    from dexvitac_lib.parallel import map_episodes
    from dexvitac_lib.testing.workloads import no_op

    t0 = time.perf_counter()
    assert map_episodes(no_op, list(range(NOOPS)), ex, "no-op", progress=False) == list(range(NOOPS))
    return (time.perf_counter() - t0) / NOOPS


CORES_PER_NODE = 32  # a common dual-socket CPU node
FS_BANDWIDTH_BPS = 1e9  # aggregate shared file system bandwidth: one NFS server on 10 GbE (~1.2 GB/s line rate)
READS_PER_EPISODE = 3  # align reads the bag, denoise its tactile, retarget its glove and pose: at most 3x its bytes


def predictions(figures: dict) -> list[dict]:
    """The cost model (``parallel.predict_wall_s``) from this benchmark's printed ``json`` figures:
    per-stage seconds of one episode on one core (local x1), the bytes an episode moves, Ray's
    start, its per-task time with 1 in flight (each task's overhead) and with 2 (the driver's
    time per task)."""
    from dexvitac_lib.parallel import ClusterModel, predict_wall_s

    rows = {r["executor"]: r for r in figures["rows"]}
    n = figures["episodes"]
    stage_s = [rows["local x1"][f"{s}_s"] / n for s in ("align", "denoise", "retarget")]
    moved = READS_PER_EPISODE * figures["in_bytes_per_episode"] + figures["out_bytes_per_episode"]
    out = []
    for episodes in (2_400, 100_000):
        for nodes in (8, 64):
            c = ClusterModel(nodes=nodes, cores_per_node=CORES_PER_NODE, fs_bandwidth_Bps=FS_BANDWIDTH_BPS,
                             start_s=rows["ray x1"]["start_s"], dispatch_s=rows["ray x2"]["task_overhead_ms"] / 1e3,
                             task_overhead_s=rows["ray x1"]["task_overhead_ms"] / 1e3)
            out.append({"episodes": episodes, "nodes": nodes, **predict_wall_s(episodes, stage_s, moved, c)})
    return out


def _outputs(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes().replace(str(out).encode(), b"<OUT>")
            for p in sorted(out.rglob("*")) if p.is_file()}


def test_scaleout_local_pool_vs_ray(tmp_path, monkeypatch, capsys):
    from dexvitac_lib import parallel
    from dexvitac_lib.parallel import Executor

    # Ray workers and spawned rollout workers import this module's tiny_act factory
    here = str(Path(__file__).parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    session = _subsession(tmp_path / "session", EPISODES)
    warm = _subsession(tmp_path / "warm", 2)
    rows, outputs, rollouts = [], {}, {}
    for backend in ("local", "ray"):
        for workers in (1, 2):
            name = f"{backend} x{workers}"
            ex = Executor(backend=backend, workers=workers, retries=1)
            start = 0.0
            if backend == "ray" and not ray.is_initialized():  # one cluster of 2 CPUs (restarting Ray
                t0 = time.perf_counter()                        # in one process crashed it once here)
                parallel.ray_connect(Executor(backend="ray", workers=2))
                parallel.map_episodes(parallel.check_visible, [()] * 2, Executor(backend="ray", workers=2), "warm-up",
                                      progress=False)
                start = time.perf_counter() - t0
            out = tmp_path / name.replace(" ", "_")
            # untimed: every worker imports the stages' and the evaluator's modules once
            _process(warm, tmp_path / f"warm_{out.name}", ex)
            _evaluate(ex, n=workers, sim_s=0.2)
            proc = _process(session, out, ex)
            ev_wall, rollouts[name] = _evaluate(ex)
            noop = _noops(ex)
            outputs[name] = _outputs(out)
            rows.append({"executor": name, "start_s": start, **{f"{k}_s": v for k, v in proc.items()},
                         "episodes_per_h": EPISODES / proc["total"] * 3600, "eval_s": ev_wall,
                         "rollouts_per_h": ROLLOUTS / ev_wall * 3600, "task_overhead_ms": noop * 1e3})
    ray.shutdown()
    first = next(iter(outputs.values()))
    for name, o in outputs.items():  # same results whichever executor ran them
        assert o == first, name
        assert rollouts[name] == next(iter(rollouts.values())), name
    in_bytes = _size(session) / EPISODES
    out_bytes = _size(tmp_path / "local_x1") / EPISODES
    with capsys.disabled():
        print(f"\nscale-out on this machine ({os.cpu_count()} cores, shared; nice'd): {EPISODES} episodes of data/sample "
              f"(align + denoise + retarget), {ROLLOUTS} rollouts of {ROLLOUT_S:.0f} s (tiny ACT, 80 px), "
              f"{NOOPS} no-op jobs")
        print(f"{'executor':10s} {'start s':>8s} {'align s':>8s} {'denoise s':>9s} {'retarget s':>10s} "
              f"{'episodes/h':>10s} {'eval s':>7s} {'rollouts/h':>10s} {'ms/task':>8s}")
        for r in rows:
            print(f"{r['executor']:10s} {r['start_s']:8.1f} {r['align_s']:8.1f} {r['denoise_s']:9.1f} "
                  f"{r['retarget_s']:10.1f} {r['episodes_per_h']:10.0f} {r['eval_s']:7.1f} {r['rollouts_per_h']:10.0f} "
                  f"{r['task_overhead_ms']:8.2f}")
        base = rows[0]
        print(f"per episode (local x1): {base['total_s'] / EPISODES:.2f} s; input {in_bytes / 1e6:.2f} MB, "
              f"outputs {out_bytes / 1e6:.2f} MB; per rollout {base['eval_s'] / ROLLOUTS:.2f} s")
        print("outputs identical across executors: yes")
        figures = {"rows": rows, "episodes": EPISODES, "in_bytes_per_episode": in_bytes,
                   "out_bytes_per_episode": out_bytes}
        print("json " + json.dumps(figures, sort_keys=True))
        print(f"predicted wall time ({CORES_PER_NODE} cores/node, shared FS {FS_BANDWIDTH_BPS / 1e9:.0f} GB/s):")
        for p in predictions(figures):
            print(f"  {p['episodes']:>7,d} episodes on {p['nodes']:>2d} nodes: {p['wall_s'] / 60:7.1f} min "
                  f"(compute {p['compute_s']:.0f} s, I/O {p['io_s']:.0f} s, dispatch {p['dispatch_s']:.0f} s; "
                  f"{p['bound']}-bound)")
