"""The executor behind every per-episode stage: the local pool and Ray give the same
outputs, a killed worker is retried then recorded, a locked output or a worker that cannot
see the data is refused, and the CLI's bad cluster options are one line each."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dataset_fixtures import make_processed, make_session
from dexvitac_lib import parallel, pipeline
from dexvitac_lib.__main__ import main
from dexvitac_lib.dataset import export as dx
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.session import load_session
from dexvitac_lib.parallel import DataLocalityError, Executor, WorkerLost, map_episodes
from dexvitac_lib.process import sync
from dexvitac_lib.safety import LOCK_FILE
from dexvitac_lib.testing.workloads import HidePaths, KillInside, kill_worker, lost_record, no_op

try:
    import ray  # noqa: F401

    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is optional and not installed here "
                                                   "(pip install -r requirements-ray.txt)")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return make_session(tmp_path_factory.mktemp("scale") / "session", episodes=2, duration_s=1.5, seed=7)


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray cluster of 2 CPUs for the module (starting one takes many seconds here)."""
    if not HAVE_RAY:
        pytest.skip("ray is optional and not installed here (pip install -r requirements-ray.txt)")
    ex = Executor(backend="ray", workers=2, retries=1)
    parallel.ray_connect(ex)
    yield ex
    ray.shutdown()


def tree(folder: Path, root: Path) -> dict[str, bytes]:
    """Every file's bytes, the run's own folder ``root`` written as <OUT>; a stage marker by
    its stage and summary (its fingerprint hashes the input files' mtimes, which differ
    between any two runs)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.name == "_COMPLETE.json":  # the export's completion stamp holds its time
            continue
        data = p.read_bytes().replace(str(root).encode(), b"<OUT>")
        if p.name == pipeline.MARKER_FILE:
            doc = json.loads(data)
            data = json.dumps([doc["stage"], doc["summary"]], sort_keys=True).encode()
        out[p.relative_to(folder).as_posix()] = data
    return out


def _jobs(folder: Path, kills: dict[int, int], n: int = 4) -> list[tuple[str, int, int]]:
    folder.mkdir(exist_ok=True)
    return [(str(folder), i, kills.get(i, 0)) for i in range(n)]


# ------------------------------------------------------------------- the interface
def test_executor_settings_are_validated():
    with pytest.raises(ConfigError, match="unknown backend 'dask'"):
        Executor(backend="dask")
    with pytest.raises(ConfigError, match="workers must be an integer >= 1"):
        Executor(workers=0)
    with pytest.raises(ConfigError, match="retries must be an integer >= 0"):
        Executor(retries=-1)
    with pytest.raises(ConfigError, match="needs --backend ray"):
        Executor(address="10.0.0.1:6379")
    with pytest.raises(ConfigError, match="workers must be an integer >= 1, got 0"):
        pipeline.ProcessConfig(workers=0)
    assert parallel.as_executor(3) == Executor(workers=3)
    with pytest.raises(ConfigError, match="worker_setup must be callable"):
        Executor(worker_setup="dexvitac_lib.testing.workloads:HidePaths")


def test_a_worker_setup_that_fails_fails_the_jobs_of_its_worker(tmp_path):
    broken = KillInside("dexvitac_lib.no_such_module", "f", "1", str(tmp_path / "count"))
    with pytest.raises(ModuleNotFoundError, match="dexvitac_lib.no_such_module"):
        map_episodes(no_op, [1, 2], Executor(workers=2, worker_setup=broken), "t", progress=False)
    assert map_episodes(no_op, [1], Executor(workers=2, worker_setup=broken), "t", progress=False) == [1]  # here: not run


# ------------------------------------------------------------------- the export's preparation
@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """(processed folder, its export in this process): 3 synthetic episodes of 1.5 s."""
    root = tmp_path_factory.mktemp("export")
    proc = make_processed(root, episodes=3, duration_s=1.5, seed=5)
    dx.export_lerobot(proc, root / "in_process", workers=1)
    return proc, root / "in_process"


def _leftovers(folder: Path) -> list[str]:
    """Hidden entries (an export's temporary folder, its staging) left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_the_export_is_the_same_byte_for_byte_on_a_process_pool(processed):
    proc, ref = processed  # every export beside the reference: the provenance holds relative paths
    dx.export_lerobot(proc, ref.parent / "pool", workers=Executor(workers=2))
    assert tree(ref.parent / "pool", ref.parent) == tree(ref, ref.parent)
    assert not _leftovers(ref.parent)


def test_an_export_worker_killed_is_rerun_then_the_export_fails_naming_the_episode(processed):
    """The export's pool is spawned (it shares nothing with this process): the fault reaches
    its workers as their setup, which kills the worker loading the second episode."""
    proc, ref = processed
    second = dx.passing_episodes(dx.processed_layout(proc))[1]
    count = ref.parent / "load-attempts"

    def kill(kills: int) -> Executor:
        count.unlink(missing_ok=True)
        return Executor(workers=2, retries=1, worker_setup=KillInside(
            "dexvitac_lib.dataset.export", "load_episode_frames", second, str(count), kills))

    dx.export_lerobot(proc, ref.parent / "rerun", workers=kill(1))
    assert count.read_text() == "2"  # killed once, and rerun
    assert tree(ref.parent / "rerun", ref.parent) == tree(ref, ref.parent)
    with pytest.raises(parallel.WorkerLost, match=f"export of episode {second}: worker process \\d+ on .* died "
                                                  "\\(killed by SIGKILL.*gave up after 2 attempts; nothing was exported"):
        dx.export_lerobot(proc, ref.parent / "lost", workers=kill(9))
    assert count.read_text() == "2"  # both attempts were killed
    count.unlink()
    assert not (ref.parent / "lost").exists() and not _leftovers(ref.parent)  # all or nothing


def test_a_bad_episode_file_fails_the_export_on_a_pool_as_in_process(tmp_path):
    proc = make_processed(tmp_path, episodes=3, duration_s=1.5, seed=5)
    ids = dx.passing_episodes(dx.processed_layout(proc))
    for k in (1, 2):  # two damaged episodes: the first in session order is named
        (proc / "retargeted" / ids[k] / dx.RETARGETED_FILE).write_bytes(b"not a parquet file")
    errors = []
    for workers in (1, Executor(workers=2)):
        with pytest.raises(RecordingError) as exc:
            dx.export_lerobot(proc, tmp_path / "ds", workers=workers)
        errors.append(str(exc.value))
    assert errors[0] == errors[1]
    assert str(proc / "retargeted" / ids[1] / dx.RETARGETED_FILE) in errors[0] and "unreadable" in errors[0]
    assert not (tmp_path / "ds").exists() and not _leftovers(tmp_path)


def test_an_export_worker_that_cannot_see_a_bag_names_its_node_and_the_path(processed, tmp_path):
    proc, _ = processed
    sess = load_session(dx.processed_layout(proc).session_dir)
    bag = str(sess.episode_dir(sess.episodes[1]).resolve())
    with pytest.raises(DataLocalityError, match=f"node {socket.gethostname()}: input {bag} not found"):
        dx.export_lerobot(proc, tmp_path / "ds", workers=Executor(workers=2, worker_setup=HidePaths((bag,))))
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------- faults
def test_local_pool_retries_a_killed_worker_then_records_the_job_as_failed(tmp_path):
    """Job 1's worker is SIGKILLed once (retried, succeeds), job 2's on every attempt."""
    res = map_episodes(kill_worker, _jobs(tmp_path / "k", {1: 1, 2: 9}), Executor(workers=2, retries=1), "t",
                       progress=False, lost=lost_record)
    assert [r["value"] for r in res] == [0, 1, 2, 3]
    assert [r.get("attempts") for r in res] == [1, 2, None, 1]
    assert res[2]["status"] == "error"
    assert f"on {socket.gethostname()} died (killed by SIGKILL" in res[2]["error"]
    assert "gave up after 2 attempts" in res[2]["error"]
    # no retries: the first kill is final; no failure record: the map raises
    res0 = map_episodes(kill_worker, _jobs(tmp_path / "k0", {1: 1}), Executor(workers=2, retries=0), "t",
                        progress=False, lost=lost_record)
    assert res0[1]["status"] == "error" and "after 1 attempts" in res0[1]["error"] and res0[3]["attempts"] == 1
    with pytest.raises(WorkerLost, match="killed by SIGKILL"):
        map_episodes(kill_worker, _jobs(tmp_path / "k1", {0: 9}), Executor(workers=2, retries=0), "t", progress=False)


def _kill_once_then_align(bag_dir, out_dir, *args, **kw):
    """sync.align_episode_dir, but the first attempt on the first episode SIGKILLs its worker."""
    flag = Path(out_dir).parent.parent / f"killed-{Path(out_dir).name}"
    if Path(out_dir).name.endswith("0000") and (os.environ.get("KILL_ALWAYS") or not flag.exists()):
        flag.touch()
        os.kill(os.getpid(), 9)
    return _ALIGN(bag_dir, out_dir, *args, **kw)


_ALIGN = sync.align_episode_dir


def test_a_worker_killed_mid_episode_in_a_stage_is_rerun_or_recorded(session, tmp_path, monkeypatch):
    clean = sync.align_session(session, tmp_path / "clean" / "aligned", workers=2, progress=False)
    monkeypatch.setattr(sync, "align_episode_dir", _kill_once_then_align)  # the forked workers inherit it
    again = sync.align_session(session, tmp_path / "killed" / "aligned", workers=2, progress=False)
    assert (tmp_path / "killed" / "killed-pipetting_0000").exists()  # it was killed, and rerun
    assert again.done == clean.done
    assert tree(tmp_path / "killed" / "aligned", tmp_path / "killed") == tree(tmp_path / "clean" / "aligned",
                                                                             tmp_path / "clean")
    monkeypatch.setenv("KILL_ALWAYS", "1")
    lost = sync.align_session(session, tmp_path / "lost" / "aligned", workers=2, progress=False)
    assert list(lost.failed) == ["pipetting_0000"]
    assert "killed by SIGKILL" in lost.failed["pipetting_0000"]
    assert lost.done == ["pipetting_0001"]  # the rest of the session completed


def test_a_rerun_of_process_retries_the_episodes_whose_worker_was_lost(session, tmp_path, monkeypatch):
    monkeypatch.setattr(sync, "align_episode_dir", _kill_once_then_align)
    monkeypatch.setenv("KILL_ALWAYS", "1")
    cfg = pipeline.ProcessConfig(workers=2)
    first = pipeline.process(session, tmp_path / "p", progress=False, config=cfg)
    assert list(first["excluded"]) == ["pipetting_0000"] and "gave up after" in first["excluded"]["pipetting_0000"]
    monkeypatch.delenv("KILL_ALWAYS")
    (tmp_path / "killed-pipetting_0000").touch()  # the worker is not killed any more
    again = pipeline.process(session, tmp_path / "p", progress=False, config=cfg)
    assert again["stages"]["align"] == "ran" and again["excluded"] == {} and again["episodes"] == 2
    assert pipeline.process(session, tmp_path / "p", progress=False, config=cfg)["stages"] == dict.fromkeys(
        pipeline.STAGES, "skipped")  # nothing lost any more: every stage is done


@needs_ray
def test_ray_retries_a_killed_worker_then_records_the_job_as_failed(tmp_path, ray_cluster):
    res = map_episodes(kill_worker, _jobs(tmp_path / "k", {1: 1, 2: 9}), ray_cluster, "t", progress=False,
                       lost=lost_record)
    assert [r["value"] for r in res] == [0, 1, 2, 3]
    assert [r.get("attempts") for r in res] == [1, 2, None, 1]
    assert res[2]["status"] == "error" and "Ray worker died" in res[2]["error"]
    assert "gave up after 2 attempts" in res[2]["error"]


# ------------------------------------------------------------------- both backends
@needs_ray
def test_process_gives_the_same_outputs_on_both_backends(session, tmp_path, ray_cluster):
    outs = {}
    for name, ex in (("local", Executor(workers=2)), ("ray", ray_cluster)):
        res = pipeline.process(session, tmp_path / name, progress=False, config=pipeline.ProcessConfig(workers=ex))
        assert res["episodes"] == 2 and res["stages"] == dict.fromkeys(pipeline.STAGES, "ran")
        outs[name] = tree(tmp_path / name, tmp_path / name)
    assert outs["local"].keys() == outs["ray"].keys()
    differ = [k for k in outs["local"] if outs["local"][k] != outs["ray"][k]]
    assert not differ


@needs_ray
def test_the_export_is_the_same_byte_for_byte_on_ray(processed, ray_cluster):
    proc, ref = processed
    dx.export_lerobot(proc, ref.parent / "ray", workers=ray_cluster)
    assert tree(ref.parent / "ray", ref.parent) == tree(ref, ref.parent)
    assert not _leftovers(ref.parent)


# ------------------------------------------------------------------- refusals
def test_an_output_locked_by_another_run_is_refused(session, tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "proc"
        out.mkdir()
        (out / LOCK_FILE).write_text(json.dumps({"pid": holder.pid, "command": "process", "since": time.time()}))
        with pytest.raises(ConfigError, match=f"locked by another run \\(pid {holder.pid}"):
            sync.align_session(session, out / "aligned", workers=2, progress=False)
        assert not (out / "aligned" / "pipetting_0000").exists()
        with pytest.raises(ConfigError, match=f"pid {holder.pid}"):
            map_episodes(kill_worker, _jobs(tmp_path / "k", {}), 2, "t", progress=False, outputs=[out])
    finally:
        holder.kill()
        holder.wait()
    # a lock left by a dead run, or held by this very process, does not stop it
    assert len(sync.align_session(session, out / "aligned", workers=2, progress=False).details) == 2


def test_a_worker_that_cannot_see_an_input_names_its_node_and_the_path(session, tmp_path, monkeypatch):
    with pytest.raises(DataLocalityError, match=f"node {socket.gethostname()}: input .*missing"):
        parallel.check_visible([str(tmp_path / "missing")])
    sess = load_session(session)
    bag = str(sess.episode_dir(sess.episodes[1]).resolve())
    monkeypatch.setattr(parallel, "_worker_sees", lambda p: p != bag)  # forked workers inherit it
    with pytest.raises(DataLocalityError, match=f"node {socket.gethostname()}: input {bag} not found"):
        sync.align_session(session, tmp_path / "aligned", workers=2, progress=False)


def test_cli_ray_without_ray_names_the_install_command(session, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    code = main(["align", str(session), "--out", str(tmp_path / "a"), "--backend", "ray"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "pip install -r requirements-ray.txt" in err[0]


@needs_ray
def test_cli_unreachable_cluster_is_one_line_naming_the_address(session, tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"127.0.0.1:{port}"
    code = main(["process", str(session), "--out", str(tmp_path / "p"), "--backend", "ray", "--ray-address", addr])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"cannot reach the Ray cluster at {addr}" in err[0]


# ------------------------------------------------------------------- the cost model
def test_cost_model_waves_bandwidth_and_dispatch():
    from dexvitac_lib.parallel import ClusterModel, predict_wall_s

    c = ClusterModel(nodes=2, cores_per_node=4, fs_bandwidth_Bps=1e6, start_s=10.0, dispatch_s=0.0, task_overhead_s=0.5)
    # 20 episodes on 8 slots: 3 waves of (2 + 0.5) s and 3 waves of (1 + 0.5) s
    p = predict_wall_s(20, [2.0, 1.0], 1e4, c)
    assert p["slots"] == 8 and p["compute_s"] == pytest.approx(12.0) and p["io_s"] == pytest.approx(0.2)
    assert p["bound"] == "compute" and p["wall_s"] == pytest.approx(22.0)
    # the same work with 10 MB per episode: the shared file system dominates
    io = predict_wall_s(20, [2.0, 1.0], 1e7, c)
    assert io["bound"] == "io" and io["wall_s"] == pytest.approx(10.0 + 200.0)
    # more nodes only help until the driver's serial dispatch is the limit
    d = predict_wall_s(10_000, [2.0], 0.0, ClusterModel(nodes=1000, dispatch_s=1e-2, start_s=0.0))
    assert d["bound"] == "dispatch" and d["wall_s"] == pytest.approx(100.0)
    with pytest.raises(ConfigError):
        predict_wall_s(10, [], 0.0, c)


# ------------------------------------------------------------------- collect and evaluate on Ray
def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@needs_ray
def test_collect_and_evaluate_on_ray_equal_the_local_pool(tmp_path, ray_cluster):
    from dexvitac_lib.eval.evaluate import Job, PolicySource, run_jobs
    from dexvitac_lib.eval.rollout import RolloutConfig, Trial
    from dexvitac_lib.sim.collect import collect_session

    kw = dict(camera=False, duration_s=0.3, progress=False)
    collect_session("pipetting", 2, 4, tmp_path / "local", workers=2, **kw)
    collect_session("pipetting", 2, 4, tmp_path / "ray", workers=ray_cluster, **kw)
    assert _files(tmp_path / "local") == _files(tmp_path / "ray")
    jobs = [Job(PolicySource("hold"), Trial(i, "erasing", 31 + i), RolloutConfig(max_duration_s=0.3)) for i in range(2)]
    local, on_ray = (run_jobs(jobs, ex, progress=False) for ex in (Executor(workers=2), ray_cluster))
    drop = ("wall_s", "policy_s")
    assert [r["status"] for r in on_ray] == ["ok", "ok"]
    assert [{k: v for k, v in r.items() if k not in drop} for r in local] == \
        [{k: v for k, v in r.items() if k not in drop} for r in on_ray]


@needs_ray
def test_a_ray_worker_without_the_package_is_refused_clearly(tmp_path):
    """A cluster whose workers cannot import dexvitac_lib.

    The workers' PYTHONPATH leads to a stand-in package that fails to import the way a missing one does: an
    editable install (environment.txt's ``-e .``) would otherwise let every local worker find the real one.
    """
    stand_in = tmp_path / "elsewhere" / "dexvitac_lib"
    stand_in.mkdir(parents=True)
    (stand_in / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'dexvitac_lib'\", name='dexvitac_lib')\n")
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        import logging, sys
        sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
        import ray
        from dexvitac_lib.parallel import Executor, map_episodes
        from dexvitac_lib.testing.workloads import no_op
        ray.init(num_cpus=1, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                 runtime_env={{"env_vars": {{"PYTHONPATH": {str(tmp_path / "elsewhere")!r}}}}})
        from dexvitac_lib.__main__ import DexViTacError
        try:
            map_episodes(no_op, [1, 2], Executor(backend="ray", workers=1), "x", progress=False)
        except DexViTacError as exc:
            print("REFUSED", exc)
    """))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, cwd=tmp_path,
                         timeout=600)
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("REFUSED")), res.stdout + res.stderr[-2000:])
    assert "No module named 'dexvitac_lib'" in line and "install this package on every node" in line
