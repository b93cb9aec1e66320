"""Phase 2 executors: one task per (sweep point, planner, episode), run serially, in a
process pool (``spawn``) or on Dask, through one code path (:func:`run_task`).

Workers never import JAX: a task carries its episode's traffic as numpy arrays. Each worker
process builds its CasADi solvers once per (config, planner) and keeps them (a process-wide
cache filled by the initializer and on first use). A crashed solver in one episode becomes
that episode's failure row; a worker process that dies (e.g. SIGKILL) is detected, its
in-flight tasks are retried once and then recorded as failed with the reason.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from types import SimpleNamespace
from typing import Any

__all__ = ["run_task", "failure_row", "SerialExecutor", "ProcessExecutor", "DaskExecutor",
           "make_executor"]

_CACHE: dict[tuple[str, str, int], Any] = {}
_CONFIGS: dict[str, Any] = {}


def _config(key: str, data: dict):
    from mcjax.config import from_dict

    if key not in _CONFIGS:
        _CONFIGS[key] = from_dict(data)
    return _CONFIGS[key]


def _planner(cfg_key: str, cfg, planner: str, n_svs: int):
    from mcjax.planners import build_planner

    k = (cfg_key, planner, n_svs)
    if k not in _CACHE:
        _CACHE[k] = build_planner(cfg, planner, n_svs)
    return _CACHE[k]


def init_worker(prebuild: list[tuple[str, dict, str, int]]) -> None:
    """Build the CasADi solvers of the given (config key, config, planner, SVs) once."""
    for key, data, planner, n_svs in prebuild:
        _planner(key, _config(key, data), planner, n_svs)


def failure_row(task: dict, reason: str) -> dict:
    return {"point": task["point"], "planner": task["planner"], "episode": task["episode"],
            "failed": True, "error": reason[-500:]}


def run_task(task: dict) -> dict:
    """Run one episode task; never raises. Returns {"row": ..., "trace": DataFrame | None}."""
    if task.get("die"):  # fault-injection hook for tests: the worker process dies
        import os
        import signal

        os.kill(os.getpid(), signal.SIGKILL)
    try:
        from mcjax.episode import run_episode

        cfg = _config(task["cfg_key"], task["cfg"])
        tr = task["traffic"]
        n_svs = tr["sv_x"].shape[1]
        obj = _planner(task["cfg_key"], cfg, task["planner"], n_svs)
        res = run_episode(cfg, task["planner"], SimpleNamespace(**tr), obj,
                          trace=task.get("trace", False))
        row = {"point": task["point"], "planner": task["planner"], "episode": task["episode"],
               "failed": False, "error": ""}
        row.update(res.metrics)
        return {"row": row, "trace": res.trace}
    except Exception as e:  # noqa: BLE001 - one episode's crash is that episode's failure
        msg = f"{type(e).__name__}: {e} | {traceback.format_exc(limit=3)}"
        return {"row": failure_row(task, msg), "trace": None}


class SerialExecutor:
    name = "serial"
    workers = 1

    def __init__(self, prebuild=()):
        init_worker(list(prebuild))

    def run(self, tasks: Iterable[dict], on_result: Callable[[dict], None]) -> None:
        for t in tasks:
            on_result(run_task(t))

    def close(self) -> None:
        pass


class ProcessExecutor:
    """ProcessPoolExecutor with the spawn context, a bounded in-flight window and recovery
    from a dead worker (its in-flight tasks are retried once)."""

    name = "process"

    def __init__(self, workers: int, prebuild=(), max_retries: int = 1):
        self.workers = workers
        self.prebuild = list(prebuild)
        self.max_retries = max_retries
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                   initializer=init_worker, initargs=(self.prebuild,))

    def run(self, tasks: Iterable[dict], on_result: Callable[[dict], None]) -> None:
        """Run all tasks; when a worker dies, the tasks that were in flight are rerun one at a
        time, so the one that kills its worker is identified: it is retried once more alone
        and then recorded as failed, the others complete normally."""
        pending: Iterator[dict] = iter(tasks)
        suspects: list[dict] = []
        inflight: dict = {}
        window = 2 * self.workers
        deaths: dict[tuple, int] = {}
        while True:
            solo = bool(suspects)
            while not solo and len(inflight) < window:
                t = next(pending, None)
                if t is None:
                    break
                inflight[self._pool.submit(run_task, t)] = t
            if solo and not inflight:
                t = suspects.pop(0)
                inflight[self._pool.submit(run_task, t)] = t
            if not inflight:
                return
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = False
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
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            if len(lost) == 1 and solo:  # died alone: this task kills its worker
                t = lost[0]
                k = (t["point"], t["planner"], t["episode"])
                deaths[k] = deaths.get(k, 0) + 1
                if deaths[k] > self.max_retries:
                    on_result({"row": failure_row(t, "worker process died (retried "
                                                     f"{self.max_retries}x)"), "trace": None})
                else:
                    suspects.insert(0, t)
            else:
                suspects.extend(lost)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """The same tasks on a Dask cluster: an existing scheduler or a LocalCluster."""

    name = "dask"

    def __init__(self, scheduler: str | None = None, local_workers: int | None = None,
                 prebuild=()):
        from dask.distributed import Client, LocalCluster

        self._cluster = None
        if scheduler:
            self._client = Client(scheduler)
        else:
            self._cluster = LocalCluster(n_workers=local_workers or 2, threads_per_worker=1,
                                         processes=True, dashboard_address=None)
            self._client = Client(self._cluster)
        self.workers = len(self._client.scheduler_info().get("workers", {})) or (local_workers or 1)
        if prebuild:
            self._client.run(init_worker, list(prebuild))

    def run(self, tasks: Iterable[dict], on_result: Callable[[dict], None]) -> None:
        from dask.distributed import as_completed

        window = 4 * max(self.workers, 1)
        it = iter(tasks)
        futs = as_completed()
        task_of: dict[str, dict] = {}

        def submit(t):
            fut = self._client.submit(run_task, t, pure=False)
            task_of[fut.key] = t
            futs.add(fut)

        for _, t in zip(range(window), it, strict=False):
            submit(t)
        for f in futs:
            t = task_of.pop(f.key)
            try:
                on_result(f.result())
            except Exception as e:  # noqa: BLE001 - e.g. KilledWorker after dask's retries
                on_result({"row": failure_row(t, f"dask: {type(e).__name__}: {e}"),
                           "trace": None})
            nxt = next(it, None)
            if nxt is not None:
                submit(nxt)
            f.release()

    def close(self) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(kind: str, workers: int | None = None, scheduler: str | None = None,
                  dask_local: int | None = None, prebuild=()):
    import os

    if kind == "serial":
        return SerialExecutor(prebuild)
    if kind == "process":
        n = workers or os.cpu_count() or 1
        return ProcessExecutor(max(1, n), prebuild)
    if kind == "dask":
        return DaskExecutor(scheduler, dask_local or workers, prebuild)
    raise ValueError(f"--executor {kind!r}: unknown (serial, process, dask)")

