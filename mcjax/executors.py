"""Phase 2 executors: one task per (sweep point, planner, episode), run serially, in a
process pool (``spawn``) or on Dask, through one code path (:func:`run_task`).

Workers never import JAX: a task carries its episode's traffic as numpy arrays. Each worker
process builds its CasADi solvers once per (config, planner) and keeps them (a process-wide
cache filled by the initializer and on first use). A crashed solver in one episode becomes
that episode's failure row; a worker process that dies (e.g. SIGKILL) is detected, its
in-flight tasks are retried once and then recorded as failed with the reason.

Episode time limit (``run.episode_timeout_s``): the episode loop checks it between steps,
and in pool workers a watchdog thread ends the process if a single solver call overruns it
by a grace period (a C call cannot be interrupted); that episode is then recorded as failed
with cause ``episode_timeout``, not retried. Pool workers ignore Ctrl-C (the main process
stops them) and die with the main process (Linux ``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import signal
import tempfile
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from mcjax.contracts import Task, TaskResult, WorkerSetup
from mcjax.io import worker_fingerprint
from mcjax.stop import check_stop, noting_sigint, users_interrupt

__all__ = ["run_task", "failure_row", "SerialExecutor", "ProcessExecutor", "DaskExecutor",
           "ExecutorError", "make_executor", "check_address_space"]

POLL_S = 0.25  # how often a waiting main process looks for a stop request

class _LRU(OrderedDict):
    """A bounded cache: the least recently used entry goes first."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        while len(self) > self.size:
            self.popitem(last=False)
        return value


# per worker process: configs by hash, planners (their CasADi solvers) by (config, planner,
# SVs); bounded, so that a sweep over many points does not grow a worker without limit
_CONFIGS = _LRU(256)
_CACHE = _LRU(24)


def _config(key: str, data):
    from mcjax.config import from_dict

    return _CONFIGS.get_or(key, lambda: from_dict(data))


class PluginFailure(RuntimeError):
    """A planner's constructor (or a sweep's module) failed in a worker: the run stops."""


def _planner(cfg_key: str, cfg, planner: str, n_svs: int):
    from mcjax.planners import build_planner

    def build():
        try:
            return build_planner(cfg, planner, n_svs)
        except BaseException as e:  # noqa: BLE001 - a plugin's constructor may raise anything
            if users_interrupt(e):  # the user's Ctrl-C goes on; SystemExit etc. are its own
                raise
            msg = " ".join(str(e).split())[:300]
            raise PluginFailure(f"planner {planner!r}: its constructor raised "
                                f"{type(e).__name__}: {msg}") from None

    return _CACHE.get_or((cfg_key, planner, n_svs), build)


TIMEOUT_GRACE_S = 30.0  # a stuck solver call may overrun the episode limit by this much
_WATCHDOG_DIR: str | None = None  # pool workers: where a timed-out task leaves its marker


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this worker when the process that started it dies, and exit now if it
    already has (``PR_SET_PDEATHSIG`` only covers a death after the call).

    Called first thing in the pool's initializer: before it, a spawned worker runs Python's
    start-up, spawn's re-import of the main module (``mcjax.cli``: click, the config) and
    the unpickling of the pool's worker loop, about 0.15 s idle and seconds on a loaded
    machine. Arming the signal earlier would mean arming it at import time, in every process
    spawned from mcjax (Dask's too), and Python's start-up would still be uncovered; so the
    gap is closed by the check instead: a worker whose main process died in it has been
    reparented (to init or a subreaper), ``os.getppid()`` no longer names that process and
    it exits, rather than building its solvers and then waiting forever on a task queue it
    holds both ends of. A death after the call is the kernel's to signal."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:
        os._exit(1)


def init_worker(setup: WorkerSetup | None = None, watchdog_dir: str | None = None,
                parent_pid: int | None = None) -> None:
    """Import the sweep's modules and build the first point's planners once. In a pool
    worker (``watchdog_dir`` set): die with the main process (``parent_pid``, first, before
    the slow solver builds) and ignore Ctrl-C.

    Never raises: a failure here would break the pool and look like a dying worker; it is
    left for the first task, which fails the same way and stops the run in one line."""
    global _WATCHDOG_DIR
    if watchdog_dir is not None:
        _die_with_parent(os.getppid() if parent_pid is None else parent_pid)
        _WATCHDOG_DIR = watchdog_dir
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    setup = setup or WorkerSetup()
    from mcjax import metrics

    metrics._KINDS.clear()  # a new run: its metric columns' kinds are learnt afresh
    with contextlib.suppress(Exception):
        _prepare(setup.modules, setup.import_paths, setup.user_metrics)
        for key, data, planner, n_svs in setup.planners:
            _planner(key, _config(key, data), planner, n_svs)


def _prepare(modules: tuple[str, ...], import_paths: tuple[str, ...],
             user_metrics: tuple[str, ...] = ()) -> None:
    """The sweep's modules and user metrics, imported in this process (once: Python caches
    imports)."""
    from mcjax.metrics import resolve_metric
    from mcjax.plugins import import_modules

    import_modules(modules, import_paths)
    for spec in user_metrics:
        resolve_metric(spec)


def _marker(task: Task) -> str:
    return f"timeout-{task.point}-{task.planner}-{task.episode}"


def _watchdog(task: Task, limit_s: float):
    """In a pool worker: a timer that, if the task overruns its limit by the grace period,
    leaves a marker naming the task and kills this process."""
    if _WATCHDOG_DIR is None or limit_s <= 0:
        return None

    def fire():
        with contextlib.suppress(OSError), open(os.path.join(_WATCHDOG_DIR, _marker(task)),
                                                "w") as fh:
            fh.write(f"{limit_s}")
        os.kill(os.getpid(), signal.SIGKILL)

    grace = float(os.environ.get("MCJAX_TIMEOUT_GRACE_S", TIMEOUT_GRACE_S))
    t = threading.Timer(limit_s + grace, fire)
    t.daemon = True
    t.start()
    return t


def failure_row(task: Task, reason: str) -> dict:
    """The row of an episode that failed (its planner's failure, or its initial state)."""
    return {"point": task.point, "planner": task.planner, "episode": task.episode,
            "failed": True, "error": reason[-500:]}


def run_task(task: Task) -> TaskResult:
    """Run one episode task; never raises. The result carries the fingerprint of the code
    and versions that computed it."""
    return dataclasses.replace(_run_task(task), worker=worker_fingerprint())


def _run_task(task: Task) -> TaskResult:
    from mcjax.config import ConfigError

    if task.die:  # fault-injection hook for tests: the worker process dies
        os.kill(os.getpid(), signal.SIGKILL)
    timer = None
    try:
        from mcjax.episode import EpisodeTimeout, run_episode
        from mcjax.metrics import MetricError, prefix_metrics

        cfg = _config(task.cfg_key, task.cfg)
        try:
            _prepare(task.modules, task.import_paths, task.user_metrics)
        except ConfigError as e:
            return TaskResult.of(task, fatal=f"in a worker: {e}")
        tr = task.traffic
        if not bool(tr.init_ok):
            return TaskResult.of(task, row=failure_row(
                task, "initial_state: no physically possible initial state in "
                      f"{int(tr.init_draws)} draws (scenario.random)"))
        try:
            obj = _planner(task.cfg_key, cfg, task.planner, tr.sv_x.shape[1])
        except PluginFailure as e:
            return TaskResult.of(task, fatal=str(e))
        timer = _watchdog(task, cfg.run.episode_timeout_s)
        if task.hang_s:  # fault-injection hook for tests: a call that never returns
            time.sleep(task.hang_s)
        res = run_episode(cfg, task.planner, tr, obj, trace=task.trace, metrics=task.metrics)
        row = {"point": task.point, "planner": task.planner, "episode": task.episode,
               "failed": False, "error": "", "init_draws": int(tr.init_draws)}
        row.update(res.metrics)
        running = None if task.running is None else prefix_metrics(res.log, cfg, task.running)
        return TaskResult.of(task, row=row, trace=res.trace, running=running)
    except EpisodeTimeout as e:
        return TaskResult.of(task, row=failure_row(task, f"episode_timeout: {e}"))
    except MetricError as e:  # a broken row contract: the run stops, nothing is mixed
        return TaskResult.of(task, fatal=f"metric: {str(e)[:480]}")
    except Exception as e:  # noqa: BLE001 - one episode's crash is that episode's failure
        msg = f"{type(e).__name__}: {e} | {traceback.format_exc(limit=3)}"
        return TaskResult.of(task, row=failure_row(task, msg))
    except BaseException as e:  # SystemExit, KeyboardInterrupt, ... raised by plugin code
        if users_interrupt(e):
            raise
        msg = " ".join(str(e).split())[:300]
        return TaskResult.of(task, fatal=(
            f"planner {task.planner!r}: raised {type(e).__name__}{': ' + msg if msg else ''} "
            "during the episode (plugin code must not exit or interrupt the run)"))
    finally:
        if timer is not None:
            timer.cancel()


def infra_result(task: Task, reason: str) -> TaskResult:
    """An episode that got no result through no fault of its planner (a worker died, a
    cluster lost it): no row; ``--resume`` computes it."""
    return TaskResult.of(task, infra=reason[-300:], worker=worker_fingerprint())


def run_tasks(tasks: list[Task]) -> list[TaskResult]:
    """Several tasks in one call (a Dask task): their results, in order."""
    return [run_task(t) for t in tasks]


class SerialExecutor:
    name = "serial"
    workers = 1

    def __init__(self, setup: WorkerSetup | None = None):
        init_worker(setup)

    def run(self, tasks: Iterable[Task], on_result: Callable[[TaskResult], None]) -> None:
        with noting_sigint():  # plugin code runs here: a Ctrl-C is told from its own
            for t in tasks:
                check_stop()
                on_result(run_task(t))

    def close(self, kill: bool = False) -> None:
        pass


class ProcessExecutor:
    """ProcessPoolExecutor with the spawn context, a bounded in-flight window and recovery
    from a dead worker (its in-flight tasks are retried once)."""

    name = "process"

    def __init__(self, workers: int, setup: WorkerSetup | None = None, max_retries: int = 1):
        self.workers = workers
        self.setup = setup or WorkerSetup()
        self.max_retries = max_retries
        self._markers = tempfile.TemporaryDirectory(prefix="mcjax-watchdog-")
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                   initializer=init_worker,
                                   initargs=(self.setup, self._markers.name, os.getpid()))

    def _timed_out(self, t: Task) -> bool:
        """The task's watchdog killed its worker (it left a marker)."""
        return os.path.exists(os.path.join(self._markers.name, _marker(t)))

    def run(self, tasks: Iterable[Task], on_result: Callable[[TaskResult], None]) -> None:
        """Run all tasks; when a worker dies, the tasks that were in flight are rerun one at a
        time, so the one that kills its worker is identified: it is retried once more alone
        and then recorded as failed, the others complete normally."""
        pending: Iterator[Task] = iter(tasks)
        suspects: list[Task] = []
        unsent: list[Task] = []  # refused by a pool that broke meanwhile: not suspects
        inflight: dict = {}
        window = 2 * self.workers
        deaths: dict[tuple, int] = {}

        def submit(t: Task) -> bool:
            try:
                inflight[self._pool.submit(run_task, t)] = t
                return True
            except BrokenProcessPool:  # a worker died after the last wait
                unsent.append(t)
                return False

        while True:
            solo = bool(suspects)
            broken = False
            while not solo and len(inflight) < window and not broken:
                t = unsent.pop(0) if unsent else next(pending, None)
                if t is None:
                    break
                broken = not submit(t)
            if solo and not inflight and not broken:
                broken = not submit(suspects.pop(0))
                if broken:  # still the suspect: it runs alone once the pool is back
                    suspects.insert(0, unsent.pop())
            if not inflight and not broken:
                if unsent:
                    continue
                return
            done: set = set()
            while not done and not broken:
                check_stop()
                done, _ = wait(list(inflight), timeout=POLL_S, return_when=FIRST_COMPLETED)
            for f in done:
                try:
                    res = f.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                on_result(res)
                inflight.pop(f)
            if not broken:
                continue
            lost = list(inflight.values())
            inflight.clear()
            self._kill_pool()
            self._pool = self._new_pool()
            for t in [t for t in lost if self._timed_out(t)]:  # not retried: it would hang again
                lost.remove(t)
                on_result(TaskResult.of(t, row=failure_row(
                    t, f"episode_timeout: a solver call exceeded run.episode_timeout_s + "
                       f"{TIMEOUT_GRACE_S:g} s; worker ended"), worker=worker_fingerprint()))
            if not lost:  # the pool broke with nothing in flight: resend what it refused
                continue
            if len(lost) == 1 and solo:  # died alone: this task kills its worker
                t = lost[0]
                k = t.key
                deaths[k] = deaths.get(k, 0) + 1
                if deaths[k] > self.max_retries:
                    on_result(infra_result(t, "its worker process died (retried "
                                              f"{self.max_retries}x)"))
                else:
                    suspects.insert(0, t)
            else:
                suspects.extend(lost)

    def _kill_pool(self) -> None:
        """Stop the pool now: cancel what has not started, terminate the workers."""
        procs = list((getattr(self._pool, "_processes", None) or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(timeout=5)
                if p.is_alive():
                    p.kill()

    def close(self, kill: bool = False) -> None:
        if kill:
            self._kill_pool()
        else:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._markers.cleanup()


class DaskExecutor:
    """The same tasks on a Dask cluster: an existing scheduler or a LocalCluster."""

    name = "dask"

    def __init__(self, scheduler: str | None = None, local_workers: int | None = None,
                 setup: WorkerSetup | None = None, batch: int = 4):
        import logging

        from dask.distributed import Client, LocalCluster

        self.batch = max(1, batch)
        self._cluster, self._warm, self._lost = None, [], False
        # a closed connection (a scheduler that died) is logged by distributed's batched
        # sender at INFO with a traceback, from its own thread, before the run can say so in
        # one line; its real errors are logged at ERROR and still show
        self._batched = logging.getLogger("distributed.batched")
        self._batched_level = self._batched.level
        self._batched.setLevel(max(logging.WARNING, self._batched_level))
        if scheduler:
            try:
                self._client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as e:
                raise ExecutorError(f"--scheduler {scheduler!r}: no Dask scheduler answered "
                                    f"within {CONNECT_TIMEOUT_S:g} s ({type(e).__name__})"
                                    ) from None
        else:
            self._cluster = LocalCluster(n_workers=local_workers or 2, threads_per_worker=1,
                                         processes=True, dashboard_address=None)
            self._client = Client(self._cluster)
        addrs = list(self._client.scheduler_info().get("workers", {}))
        self.workers = len(addrs) or (local_workers or 1)
        # each worker builds its planners as its first task, while phase 1 starts here (as
        # the process pool's initializer does); a blocking client.run would serialise them
        self._warm = [self._client.submit(init_worker, setup, workers=[a],
                                          allow_other_workers=False, pure=False)
                      for a in addrs] if setup else []

    def run(self, tasks: Iterable[Task], on_result: Callable[[TaskResult], None]) -> None:
        try:
            self._run(tasks, on_result)
        except (CancelledError, OSError) as e:
            if self._client.status in ("running", "connecting") and not isinstance(
                    e, CancelledError):
                raise
            self._lost = True
            raise ExecutorError(f"the Dask scheduler was lost ({type(e).__name__}); rows "
                                "written so far are kept; `mcjax run ... --resume` continues "
                                "once it is back") from None

    def _run(self, tasks: Iterable[Task], on_result: Callable[[TaskResult], None]) -> None:
        """Tasks go to the cluster ``batch`` at a time (one Dask task runs several episodes:
        the scheduler's per-task cost is paid once per batch); results are the same."""
        from dask.distributed import wait as dask_wait

        window = 2 * max(self.workers, 1)
        it = iter(tasks)
        inflight: dict = {}

        def submit() -> None:
            group = [t for _, t in zip(range(self.batch), it, strict=False)]
            if group:
                inflight[self._client.submit(run_tasks, group, pure=False)] = group

        for _ in range(window):
            submit()
        while inflight:
            check_stop()
            try:
                done, _ = dask_wait(list(inflight), timeout=POLL_S,
                                    return_when="FIRST_COMPLETED")
            except TimeoutError:
                continue
            for f in done:
                group = inflight.pop(f)
                try:
                    results = f.result()
                except CancelledError:
                    raise
                except Exception as e:  # noqa: BLE001 - e.g. KilledWorker after dask's retries
                    results = [infra_result(t, f"dask: {type(e).__name__}: {e}")
                               for t in group]
                f.release()
                for res in results:
                    on_result(res)
                submit()

    def close(self, kill: bool = False) -> None:
        import logging

        for f in self._warm:
            with contextlib.suppress(Exception):
                f.release()
        self._warm = []
        # a client closed while it reconnects to a lost scheduler logs a traceback of its own
        # reconnection (from its own threads, also after close returns); the run has said in
        # one line what happened, and it is ending
        if self._lost:
            for name in ("distributed.client", "distributed.batched", "distributed.core"):
                logging.getLogger(name).setLevel(logging.CRITICAL + 1)
        with contextlib.suppress(Exception):
            self._client.close()
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close()
        if not self._lost:
            self._batched.setLevel(self._batched_level)


class ExecutorError(RuntimeError):
    """An executor that cannot start (e.g. an unreachable Dask scheduler)."""


# the address space a process running episodes needs before it starts: JAX's compiler
# (XLA, LLVM) reserves about 2 GB of virtual memory as it loads (a tiny serial run dies at
# 1.8 GB and completes at 2 GB on two cores), and every thread it starts, one or more per
# core, reserves its stack; below that the process dies inside C++ (an abort or a
# segmentation fault, sometimes a bad_alloc traceback), so it is refused first
MIN_ADDRESS_SPACE_BYTES = 2_500 * 2**20
ADDRESS_SPACE_PER_CORE_BYTES = 64 * 2**20


def check_address_space(what: str = "a run") -> None:
    """An address-space limit (``ulimit -v``, RLIMIT_AS) too small for JAX and the solvers
    to start is one line naming it, an :class:`ExecutorError`, before anything loads."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    need = MIN_ADDRESS_SPACE_BYTES + ADDRESS_SPACE_PER_CORE_BYTES * (os.cpu_count() or 1)
    if soft != resource.RLIM_INFINITY and soft < need:
        raise ExecutorError(f"the address-space limit (ulimit -v) is {soft / 2**30:.2f} GiB; "
                            f"{what} needs at least {need / 2**30:.2f} GiB on "
                            f"{os.cpu_count() or 1} cores to load JAX and the solvers (raise "
                            "it: ulimit -v unlimited)")


CONNECT_TIMEOUT_S = 5.0


def make_executor(kind: str, workers: int | None = None, scheduler: str | None = None,
                  dask_local: int | None = None, setup: WorkerSetup | None = None,
                  dask_batch: int = 4):
    import os

    if kind == "serial":
        return SerialExecutor(setup)
    if kind == "process":
        n = workers or os.cpu_count() or 1
        return ProcessExecutor(max(1, n), setup)
    if kind == "dask":
        return DaskExecutor(scheduler, dask_local or workers, setup, dask_batch)
    raise ValueError(f"--executor {kind!r}: unknown (serial, process, dask)")

