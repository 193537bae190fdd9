"""Per-episode work on a local process pool or a Ray cluster, in order, with a progress bar.

Every per-episode stage (align, denoise, retarget, the export's preparation, replay,
collect, evaluate) maps one picklable job per episode through :func:`map_episodes` (or
:func:`iter_episodes`, which yields the results in job order as they come). Where the jobs
run is an :class:`Executor`:

- ``local`` (the default): worker processes on this machine, fed one job at a time. One
  worker (or one job) runs in this process, which keeps tracebacks and debuggers simple.
  Workers die with their parent: on Linux each asks the kernel for SIGKILL when its parent
  exits (``prctl(PR_SET_PDEATHSIG)``), so a ``kill -9`` of a run leaves no worker behind.
- ``ray``: tasks on a Ray cluster, one per episode, at most ``workers`` in flight; the
  cluster at ``address`` (``host:port``, ``ray://host:port`` or ``auto``) or, without one,
  a local cluster of ``workers`` CPUs started here. Ray is optional
  (``pip install -r requirements-ray.txt``).

Both backends give the same results: the same function runs on the same job, and the
results come back in job order. What travels is small: a job carries paths and configs,
a worker reads its episode from the path and writes its outputs beside it, and only the
stage's report comes back. Every node must therefore see the inputs and outputs **at the
same path** (a shared file system such as NFS or Lustre, or object storage mounted as a
path); a worker checks the inputs the driver sees before it starts and refuses with the
node's name and the missing path (:class:`DataLocalityError`).

Faults: a worker that dies mid-job (killed, out of memory, a node lost) gets its job
again up to ``retries`` times; after that the job gets the stage's failure record (the
``lost`` callback, with the reason) and the other jobs complete. An exception inside a job
is not retried (it would happen again): it stops the map and is raised here.

A worker's own settings: ``Executor.worker_setup`` is run once in each worker process (pool
or Ray) before its first job. It is the one hook into the workers: a spawned pool worker
(the export's) or a Ray worker does not inherit a change made in this process at run time.
The tests inject their faults through it (:mod:`dexvitac_lib.testing.workloads`).
"""
from __future__ import annotations

import ctypes
import json
import multiprocessing as mp
import os
import pickle
import signal
import socket
import sys
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from tqdm.auto import tqdm

from dexvitac_lib.errors import ConfigError, DexViTacError
from dexvitac_lib.safety import LOCK_FILE, pid_alive

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
BACKENDS = ("local", "ray")
RAY_INSTALL = "pip install -r requirements-ray.txt"
CONNECT_TIMEOUT_S = 5.0  # a reachable head node answers a TCP connect at once; a wrong address never does


class DataLocalityError(DexViTacError):
    """A worker cannot see an input that the driver sees (no shared file system there)."""


class WorkerLost(DexViTacError):
    """A job's worker died on every attempt and the stage gave no failure record for it."""


@dataclass(frozen=True)
class Executor:
    """Where per-episode jobs run.

    Attributes:
        backend: "local" (processes on this machine) or "ray".
        workers: jobs at once (local: processes, 1 = in this process; ray: tasks in flight,
            and the CPUs of a local cluster started here).
        address: ray only: the cluster to join (``host:port``, ``ray://host:port``,
            ``auto``); None starts a local cluster.
        retries: how many more times a job whose worker died is run (>= 0).
        worker_setup: None, or a picklable callable (a module-level function, or an
            instance of a module-level class) called with no argument once in each worker
            process before its first job, e.g. to configure logging there; not called
            when the jobs run in this process (one worker or one job). An exception in it
            fails each job of that worker, as an exception in the job would.
    """

    backend: str = "local"
    workers: int = 2
    address: str | None = None
    retries: int = 1
    worker_setup: Callable[[], None] | None = None

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"unknown backend {self.backend!r} (choose from {', '.join(BACKENDS)})")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f"workers must be an integer >= 1, got {self.workers!r}")
        if not isinstance(self.retries, int) or self.retries < 0:
            raise ConfigError(f"retries must be an integer >= 0, got {self.retries!r}")
        if self.address is not None and self.backend != "ray":
            raise ConfigError(f"a cluster address ({self.address}) needs --backend ray")
        if self.worker_setup is not None and not callable(self.worker_setup):
            raise ConfigError(f"worker_setup must be callable or None, got {self.worker_setup!r}")
        if self.backend == "ray":
            _import_ray()


def as_executor(workers: "int | Executor") -> Executor:
    """An :class:`Executor` from a stage's ``workers`` argument (a process count or an Executor)."""
    if isinstance(workers, Executor):
        return workers
    if isinstance(workers, bool) or not isinstance(workers, int):
        raise ConfigError(f"workers must be an integer >= 1 or an Executor, got {workers!r}")
    return Executor(workers=workers)


def add_executor_options(parser) -> None:
    """``--backend`` and ``--ray-address`` on a subcommand that has ``--workers``;
    :func:`executor_from_args` turns them into an Executor."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="where episodes run: local processes, or a Ray cluster (needs " + RAY_INSTALL + ")")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="with --backend ray: the cluster (host:port, ray://host:port or auto); "
                             "default: start a local one")
    parser.add_argument("--retries", type=int, default=1, help="reruns of an episode whose worker died")


def executor_from_args(args) -> None:
    """Replace ``args.workers`` by the Executor that the options of :func:`add_executor_options` name."""
    if hasattr(args, "backend") and hasattr(args, "workers"):
        args.workers = Executor(backend=args.backend, workers=args.workers if args.workers is not None else 2,
                                address=args.ray_address, retries=args.retries)
        if args.ray_address is not None:  # before any stage starts: one line, not a half-run
            _check_reachable(args.ray_address)


# ----------------------------------------------------------------- checks ----
def lock_holder(folder: str | Path) -> tuple[int, Path] | None:
    """(pid, lock file) of another live run holding ``folder`` or one of its parents, else None."""
    for f in (Path(folder).resolve(), *Path(folder).resolve().parents):
        lock = f / LOCK_FILE
        if not lock.is_file():
            continue
        try:
            pid = int(json.loads(lock.read_text()).get("pid", -1))
        except (OSError, ValueError, AttributeError, TypeError):
            continue  # torn or vanished: its writer is gone
        if pid != os.getpid() and pid_alive(pid):
            return pid, lock
    return None


def check_unlocked(outputs: Iterable[str | Path]) -> None:
    """Refuse (ConfigError) when another live run holds a lock on any of the output folders."""
    for out in outputs:
        held = lock_holder(out)
        if held:
            raise ConfigError(f"{out} is locked by another run (pid {held[0]}; lock {held[1]}): "
                              "wait for it to finish, or choose another output folder")


def _worker_sees(path: str) -> bool:
    return os.path.exists(path)


def check_visible(paths: Iterable[str]) -> None:
    """In a worker: every path the driver saw must be here too (DataLocalityError otherwise)."""
    for p in paths:
        if not _worker_sees(p):
            raise DataLocalityError(f"node {socket.gethostname()}: input {p} not found; every node must see the "
                                    "session and output folders at the same path (a shared file system)")


def _driver_inputs(inputs: Callable[[Any], Iterable[Any]] | None, jobs: Sequence[Any]) -> list[tuple[str, ...]]:
    """Per job, the absolute input paths that exist here (a path missing here is the stage's
    own per-episode error, not a locality problem)."""
    if inputs is None:
        return [()] * len(jobs)
    out = []
    for job in jobs:
        paths = [Path(p) for p in inputs(job) if p is not None]
        out.append(tuple(str(p.resolve()) for p in paths if p.exists()))
    return out


# ----------------------------------------------------------------- one job ----
def _single_threaded() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "torch" in sys.modules:  # a shared CPU: one thread per worker, as Ray gives its tasks
        sys.modules["torch"].set_num_threads(1)


def _run_one(fn: Callable[[Any], Any], job: Any, paths: Sequence[str]) -> tuple[str, Any]:
    """("ok", result) or ("err", exception), in a worker."""
    try:
        check_visible(paths)
        return "ok", fn(job)
    except Exception as exc:  # noqa: BLE001 - sent to the driver, which raises it
        return "err", exc


_SETUPS_RUN: set[bytes] = set()  # in a worker: the worker_setup hooks this process has run (pickled)


def _setup_once(setup: Callable[[], None] | None) -> None:
    """Run an Executor's ``worker_setup`` in this worker unless it already ran here. A Ray
    worker process runs many tasks, each with its own unpickled copy of the hook, so hooks
    are compared by their pickled bytes (an instance without ``__eq__`` would otherwise run
    again for every task). What a hook changes stays in that worker process for its life."""
    if setup is None:
        return
    key = pickle.dumps(setup)
    if key not in _SETUPS_RUN:
        setup()
        _SETUPS_RUN.add(key)


def _die_with_parent(parent_pid: int) -> None:
    """Worker start: SIGKILL this worker when its parent dies (Linux; elsewhere a no-op)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the request was made
        os._exit(1)


def _local_worker(conn, parent_pid: int, fn: Callable[[Any], Any], setup: Callable[[], None] | None) -> None:
    """A pool process: runs the jobs it is sent until it receives None."""
    _die_with_parent(parent_pid)
    _single_threaded()
    try:
        _setup_once(setup)
        failed = None
    except Exception as exc:  # noqa: BLE001 - every job of this worker reports it
        failed = exc
    while True:
        msg = conn.recv()
        if msg is None:
            return
        job, paths = msg
        out = ("err", failed) if failed is not None else _run_one(fn, job, paths)
        try:
            conn.send(out)
        except Exception as exc:  # noqa: BLE001 - an unpicklable result or exception
            conn.send(("err", DexViTacError(f"a worker's result could not be sent back: {exc.__class__.__name__}: "
                                            f"{exc}; original: {out[1]!r}"[:2000])))


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}, exit code {code}"
        except ValueError:
            return f"killed by signal {-code}, exit code {code}"
    return f"exit code {code}"


# ----------------------------------------------------------------- local pool ----
def _local(fn, jobs, paths, ex: Executor, lost, start: str | None) -> Iterator[tuple[int, Any]]:
    """(job index, result) as jobs finish, on ``ex.workers`` processes fed one job at a time."""
    ctx = mp.get_context(start)
    queue = deque(range(len(jobs)))
    attempts = [0] * len(jobs)
    busy: dict[Any, tuple[Any, int]] = {}  # connection -> (process, job index)
    procs = []

    def launch() -> None:
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_local_worker, args=(child, os.getpid(), fn, ex.worker_setup), daemon=True)
        proc.start()
        child.close()
        procs.append(proc)
        feed(parent, proc)

    def feed(conn, proc) -> None:
        if queue:
            i = queue.popleft()
            attempts[i] += 1
            conn.send((jobs[i], paths[i]))
            busy[conn] = (proc, i)
        else:
            conn.send(None)
            conn.close()

    try:
        for _ in range(min(ex.workers, len(jobs))):
            launch()
        while busy:
            ready = wait([*busy, *(proc.sentinel for proc, _ in busy.values())])
            for conn in [c for c in busy if c in ready or busy[c][0].sentinel in ready]:
                proc, i = busy.pop(conn)
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError):  # the worker died mid-job
                    proc.join(timeout=10)
                    conn.close()
                    why = (f"worker process {proc.pid} on {socket.gethostname()} died ({_exit_text(proc.exitcode)})")
                    if attempts[i] <= ex.retries:
                        queue.appendleft(i)  # run it again first
                    else:
                        yield i, _give_up(lost, jobs[i], f"{why}; {GAVE_UP} {attempts[i]} attempts")
                    if queue:
                        launch()
                    continue
                if kind == "err":
                    raise payload
                yield i, payload
                feed(conn, proc)
    finally:
        for proc in procs:  # normally each got None and exits; after an error the busy ones are killed
            if busy and proc.is_alive():
                proc.kill()
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join()


GAVE_UP = "gave up after"  # in every lost job's reason: what a rerun must retry (:func:`is_lost`)


def is_lost(reason: str) -> bool:
    """True for a failure reason that says the job's worker was lost (killed, crashed), not
    that the episode itself is bad: a rerun should try such an episode again."""
    return GAVE_UP in reason


def _give_up(lost, job, why: str) -> Any:
    if lost is None:
        raise WorkerLost(why)
    return lost(job, why)


# ----------------------------------------------------------------- ray ----
def _import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--backend ray needs Ray, which is not installed here: {RAY_INSTALL}") from None
    return ray


def _check_reachable(address: str) -> None:
    """One line naming the address when nothing answers there (Ray itself retries for minutes)."""
    if address == "auto":
        return
    host_port = address.split("://", 1)[-1].rstrip("/")
    host, _, port = host_port.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"Ray cluster address {address!r} is not host:port, ray://host:port or auto")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ConfigError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc.__class__.__name__})") from None


_RAY_CONNECTED: list[str | None] = [None]  # the address this process joined ("" = a local cluster)


def ray_connect(ex: Executor):
    """The ``ray`` module, connected to ``ex.address`` or to a local cluster of ``ex.workers``
    CPUs started here (kept for the rest of this process; a connection to the same cluster,
    or one made by the caller, is reused)."""
    import logging

    ray = _import_ray()
    if ex.address is not None:
        _check_reachable(ex.address)
    want = ex.address or ""
    if ray.is_initialized():
        if _RAY_CONNECTED[0] in (None, want) or (ex.address is None):
            return ray
        ray.shutdown()
    package_root = str(Path(__file__).resolve().parents[1])
    _RAY_CONNECTED[0] = want
    if ex.address is not None:
        try:
            ray.init(address=ex.address, logging_level=logging.WARNING, log_to_driver=False)
        except Exception as exc:  # noqa: BLE001 - ray raises ConnectionError, RuntimeError, ...
            raise ConfigError(f"cannot join the Ray cluster at {ex.address}: "
                              f"{str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__}") from None
    else:  # workers of a local cluster import this very package
        path = os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH")) if p)
        ray.init(num_cpus=ex.workers, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
    return ray


def _ray_task(fn: Callable[[Any], Any], job: Any, paths: Sequence[str],
              setup: Callable[[], None] | None) -> tuple[str, Any]:
    """A Ray task: one job, as a local pool worker runs it."""
    _single_threaded()
    try:
        _setup_once(setup)
    except Exception as exc:  # noqa: BLE001 - sent to the driver, which raises it
        return "err", exc
    return _run_one(fn, job, paths)


def _ray(fn, jobs, paths, ex: Executor, lost) -> Iterator[tuple[int, Any]]:
    ray = ray_connect(ex)
    from ray import exceptions as rex

    task = ray.remote(_ray_task).options(num_cpus=1, max_retries=ex.retries, retry_exceptions=False)
    fn_ref = ray.put(fn)
    todo = deque(range(len(jobs)))
    pending: dict[Any, int] = {}

    def submit() -> None:
        while todo and len(pending) < ex.workers:
            i = todo.popleft()
            pending[task.remote(fn_ref, jobs[i], paths[i], ex.worker_setup)] = i

    try:
        submit()
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(done[0])
            try:
                kind, payload = ray.get(done[0])
            except (rex.WorkerCrashedError, rex.NodeDiedError, rex.ObjectLostError, rex.OwnerDiedError) as exc:
                yield i, _give_up(lost, jobs[i], f"Ray worker died ({exc.__class__.__name__}); {GAVE_UP} "
                                                 f"{ex.retries + 1} attempts")
                submit()
                continue
            except rex.RayTaskError as exc:  # the task could not even start: the worker lacks the package
                first = next((ln for ln in str(exc).splitlines() if "Error" in ln), str(exc).splitlines()[0])
                node = f" on node {exc.ip}" if getattr(exc, "ip", None) else ""
                raise DexViTacError(f"a Ray worker{node} could not run {getattr(fn, '__qualname__', fn)} "
                                    f"({first.strip()}); install this package on every node (pip install -e .)") from None
            if kind == "err":
                raise payload
            yield i, payload
            submit()
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


# ----------------------------------------------------------------- the interface ----
def iter_episodes(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: "int | Executor" = 2, *,
                  lost: Callable[[Any, str], Any] | None = None,
                  inputs: Callable[[Any], Iterable[Any]] | None = None,
                  outputs: Iterable[str | Path] = (), start: str | None = None) -> Iterator[Any]:
    """``fn(job)`` for each job, yielded in job order as soon as each is ready.

    Args:
        fn: a module-level function (it is sent to workers by reference); every job picklable.
        workers: a process count or an :class:`Executor`.
        lost: ``lost(job, reason)`` -> the stage's failure record for a job whose worker
            died on every attempt (None: raise :class:`WorkerLost`).
        inputs: ``inputs(job)`` -> the paths the job reads; a worker refuses
            (:class:`DataLocalityError`) when it cannot see one that the driver sees.
        outputs: folders the jobs write into; refused when another live run locks one.
        start: local pool: the multiprocessing start method (None: the platform's;
            "spawn" gives workers that share no state with this process).
    """
    ex = as_executor(workers)
    check_unlocked(outputs)
    jobs = list(jobs)
    paths = _driver_inputs(inputs, jobs)
    if ex.backend == "local" and (ex.workers <= 1 or len(jobs) <= 1):
        for job, p in zip(jobs, paths):
            check_visible(p)
            yield fn(job)
        return
    stream = _ray(fn, jobs, paths, ex, lost) if ex.backend == "ray" else _local(fn, jobs, paths, ex, lost, start)
    ready: dict[int, Any] = {}
    nxt = 0
    try:
        for i, res in stream:
            ready[i] = res
            while nxt in ready:
                yield ready.pop(nxt)
                nxt += 1
    finally:
        stream.close()


def map_episodes(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: "int | Executor", desc: str,
                 progress: bool = True, *, unit: str = "episode", **kw: Any) -> list[Any]:
    """``[fn(job) for job in jobs]`` on the executor ``workers`` (a process count or an
    :class:`Executor`), with a tqdm bar labelled ``desc`` (hidden when ``progress`` is
    false); ``kw`` as :func:`iter_episodes`."""
    results: list[Any] = []
    with tqdm(total=len(jobs), desc=desc, unit=unit, disable=not progress) as bar:
        for res in iter_episodes(fn, jobs, workers, **kw):
            results.append(res)
            bar.update()
    return results


# ----------------------------------------------------------------- cost model ----
@dataclass(frozen=True)
class ClusterModel:
    """The assumptions of :func:`predict_wall_s`.

    Attributes:
        nodes: machines; cores_per_node: one job per core.
        fs_bandwidth_Bps: aggregate bandwidth of the shared file system, bytes/s (every
            episode's bytes go through it: it is shared by all nodes).
        start_s: cluster start and the workers' first imports, s.
        dispatch_s: the driver's time per task (submitting it and taking its report
            back), s; the driver does this serially, so it bounds the task rate.
        task_overhead_s: each task's own overhead on its worker (scheduling, argument and
            report transfer), s.
    """

    nodes: int
    cores_per_node: int = 32
    fs_bandwidth_Bps: float = 1e9
    start_s: float = 30.0
    dispatch_s: float = 1e-3
    task_overhead_s: float = 1e-3

    def __post_init__(self) -> None:
        if self.nodes < 1 or self.cores_per_node < 1 or self.fs_bandwidth_Bps <= 0:
            raise ConfigError(f"ClusterModel: nodes and cores_per_node >= 1, bandwidth > 0; got {self}")


def predict_wall_s(episodes: int, stage_s: Sequence[float], bytes_per_episode: float,
                   cluster: ClusterModel) -> dict[str, Any]:
    """Predicted wall time of per-episode stages over ``episodes`` on ``cluster``.

    Each stage is a barrier (``process`` runs align on every episode, then denoise, ...):
    a stage takes ``ceil(episodes / slots)`` waves of its per-episode time plus the task
    overhead, with ``slots = nodes * cores_per_node``. Two other limits may dominate: the
    shared file system moves ``episodes * bytes_per_episode`` at ``fs_bandwidth_Bps``, and
    the driver handles one task per ``dispatch_s``. The three overlap, so the wall time is
    the start plus the largest of them.

    Args:
        episodes: how many; stage_s: per stage, the measured seconds of one episode on one
            core; bytes_per_episode: bytes read and written per episode over all stages.
    Returns:
        {"wall_s", "compute_s", "io_s", "dispatch_s", "bound" (which limit dominates), "slots"}.
    """
    if episodes < 0 or not stage_s or any(s < 0 for s in stage_s) or bytes_per_episode < 0:
        raise ConfigError("predict_wall_s: episodes >= 0, at least one stage, times and bytes >= 0")
    slots = cluster.nodes * cluster.cores_per_node
    waves = -(-episodes // slots)
    compute = sum(waves * (s + cluster.task_overhead_s) for s in stage_s)
    io = episodes * bytes_per_episode / cluster.fs_bandwidth_Bps
    dispatch = episodes * len(stage_s) * cluster.dispatch_s
    limits = {"compute": compute, "io": io, "dispatch": dispatch}
    bound = max(limits, key=limits.get)
    return {"wall_s": cluster.start_s + limits[bound], "compute_s": compute, "io_s": io, "dispatch_s": dispatch,
            "bound": bound, "slots": slots}
