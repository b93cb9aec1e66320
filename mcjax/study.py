"""Run a sweep end to end (docs/design.md §4.2-4.4): phase 1 (vmapped traffic per chunk, in
this process) feeds phase 2 (one :class:`mcjax.contracts.Task` per (point, planner,
episode) on an executor); :class:`mcjax.contracts.TaskResult` rows stream to the output
directory as they arrive.

The steps, so that a run that cannot succeed touches nothing:

1. :func:`plan_study`: every point's config and input file validated (when the sweep was
   loaded), plugins resolved, the output directory's preconditions checked
   (:meth:`mcjax.io.OutputDir.check`), a resume compared with the run it continues (sweep,
   inputs and plugins by content hash, output options, dependency versions);
2. :func:`run_study` locks the output and starts the executor (a Dask scheduler must answer
   within a few seconds); only then is the first manifest written;
3. the tasks run; :class:`_Collector` buffers rows and writes them in parts;
4. completion: the parts are compacted, and the run is complete only when every expected
   row is there (:class:`IncompleteRun` otherwise).

An interrupted run keeps the rows it wrote (``--resume`` continues it); an interrupted
overwrite leaves the old output as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mcjax.config import ConfigError, config_hash, to_dict
from mcjax.contracts import EpisodeTraffic, Task, TaskKey, TaskResult, WorkerSetup
from mcjax.io import (
    FORMAT,
    IDENTITY,
    OutputDir,
    OutputError,
    code_fingerprint,
    file_sha256,
    identity,
    output_entries,
    provenance,
    resource_named,
    row_keys,
    versions,
    worker_fingerprint,
)
from mcjax.planners import get_spec
from mcjax.sweep import Sweep, SweepPoint, input_files

__all__ = ["run_study", "plan_study", "StudyPlan", "input_hashes", "IncompleteRun",
           "UserCodeError", "task_traffic", "policies_of", "failed_run"]

log = logging.getLogger("mcjax")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def input_hashes(sweep: Sweep, points) -> dict[str, str]:
    """sha256 of everything outside the sweep file that shapes the results: each
    distribution file (the shipped one too), mcjax's code, and the code of every plugin the
    sweep uses that is not mcjax's (planners, user metrics, SV models, modules), named with
    its distribution and version where it has one."""
    from importlib import resources

    from mcjax.distribution import BUILTIN_FILE
    from mcjax.plugins import plugin_provenance
    from mcjax.traffic.models import model_names

    out: dict[str, str] = {"mcjax code": code_fingerprint()}
    for pt in points:
        if not pt.config.distribution.path:
            ref = resources.files("mcjax").joinpath("data", BUILTIN_FILE)
            out["distribution (built in)"] = hashlib.sha256(ref.read_bytes()).hexdigest()
        for key, path in input_files(pt.config).items():
            out[f"{key} {path}"] = file_sha256(path)
    models = sorted({m for pt in points for m in model_names(pt.config)})
    for label, info in plugin_provenance(sweep.planners, sweep.metric_names, models,
                                         sweep.modules).items():
        where = (f"{info['distribution']} {info['version']}, " if info["distribution"] else "")
        out[f"{label} ({where}module {info['module']})"] = info["sha256"]
    return out


def _tasks(sweep: Sweep, points: list[SweepPoint], done: set[TaskKey], traces: bool,
           chunk: int | None = None) -> Iterator[Task]:
    """One task per (point, planner, episode) not yet done; the traffic of each chunk of
    episodes comes from one vmapped call, shared by every planner (common random numbers)."""
    from mcjax.metrics import BUILTIN
    from mcjax.stop import check_stop
    from mcjax.traffic.phase import traffic_for_episodes

    metrics = tuple(dict.fromkeys([*BUILTIN, *sweep.metric_names]))
    for pt in points:
        cfg = pt.config
        key = config_hash(cfg)
        data = to_dict(cfg)
        todo = [e for e in range(sweep.episodes)
                if any((pt.index, p, e) not in done for p in sweep.planners)]
        if not todo:
            continue
        policies = policies_of(sweep.planners)
        for idx, batch in traffic_for_episodes(cfg, todo, policies, chunk, lean=True):
            check_stop()
            for j, e in enumerate(idx):
                for planner in sweep.planners:
                    if (pt.index, planner, int(e)) in done:
                        continue
                    traffic = task_traffic(batch, j, get_spec(planner).occupancy)
                    yield Task(point=pt.index, planner=planner, episode=int(e), cfg_key=key,
                               cfg=data, traffic=traffic, trace=traces, metrics=metrics,
                               user_metrics=sweep.metrics, modules=sweep.modules,
                               import_paths=sweep.import_paths)


def task_traffic(batch, j: int, policy: str | None) -> EpisodeTraffic:
    """Episode ``j`` of a traffic batch, with only the occupancy ``policy`` (a planner's)."""
    return EpisodeTraffic(
        ev_init=batch.ev_init[j], init_draws=int(batch.init_draws[j]),
        init_ok=bool(batch.init_ok[j]), sv_x=batch.sv_x[j], sv_v=batch.sv_v[j],
        sv_a=batch.sv_a[j], acc_bounds=batch.acc_bounds[j],
        occupancy={policy: batch.occupancy[policy][j]} if policy else {},
        occupancy_empty={}, needs_full=bool(batch.needs_full[j]))


def policies_of(planners) -> list[str]:
    """The occupancy policies the planners read (the traffic phase computes only those)."""
    from mcjax.traffic.phase import POLICIES

    return sorted({get_spec(p).occupancy for p in planners if get_spec(p).occupancy},
                  key=POLICIES.index) or ["estimated"]


def _check_resume(old: dict | None, sweep: Sweep, inputs: dict[str, str], options: dict,
                  root: str) -> None:
    """A resume continues only the same sweep on the same inputs, with the same output
    options and the same dependency versions: rows of two of them never mix."""
    if old is None:
        return
    if old.get("sweep") != json.loads(json.dumps(sweep.to_dict())):
        raise OutputError(f"--resume {root}: the sweep differs from the one this "
                          "directory was started with")
    before = old.get("inputs", {})
    for k in sorted(set(before) | set(inputs)):
        if before.get(k) != inputs.get(k):
            was, now = (str(x)[:12] if x else "absent" for x in (before.get(k), inputs.get(k)))
            raise OutputError(f"--resume {root}: {k} changed since the run started "
                              f"(sha256 {was}… -> {now}…); rows of two inputs would mix "
                              "(use a new --out, or --overwrite)")
    was_opts = old.get("options", {"traces": False, "format": "parquet"})
    for k, v in options.items():
        if was_opts.get(k) != v:
            flag = {"traces": "--traces", "format": "--format"}.get(k, k)
            raise OutputError(f"--resume {root}: {flag} = {v!r} but the run was started with "
                              f"{was_opts.get(k)!r}; resume with the same options (or use "
                              "--overwrite)")
    for k, v in versions().items():
        if k in old and old[k] != v:
            raise OutputError(f"--resume {root}: {k} {old[k]} -> {v} since the run started; "
                              "rows computed by two versions would mix (use a new --out, or "
                              "--overwrite)")


@dataclass(frozen=True, kw_only=True)
class StudyPlan:
    """Everything a run is decided by, computed before anything is touched."""

    sweep: Sweep
    points: list[SweepPoint]
    inputs: dict[str, str]  # content hashes of every input (see :func:`input_hashes`)
    options: dict[str, Any]  # output options a resume must match
    expected: frozenset[TaskKey]
    out: OutputDir
    previous: dict | None  # the manifest of the run a resume continues
    setup: WorkerSetup


def plan_study(sweep: Sweep, out_dir: str | Path, *, resume: bool = False,
               overwrite: bool = False, traces: bool = False, fmt: str = "parquet",
               figures: tuple[str, ...] = ()) -> StudyPlan:
    """Step 1 of a run: check everything, touch nothing. ``figures``: the names of the
    figures the run draws into its output."""
    if fmt not in ("parquet", "csv"):
        raise ConfigError(f"fmt = {fmt!r}: the output format is 'parquet' or 'csv'")
    points = sweep.points()
    inputs = input_hashes(sweep, points)
    options = {"traces": bool(traces), "format": fmt}
    out = OutputDir(out_dir, resume=resume, overwrite=overwrite, kind="run",
                    entries=output_entries("run", options, figures))
    previous = out.check()
    _check_resume(previous, sweep, inputs, options, out.label)
    # workers build the first point's planners while phase 1 starts; the others lazily, on
    # their first task (a sweep of many points need not wait for all of them)
    first = points[0]
    setup = WorkerSetup(
        planners=tuple((config_hash(first.config), to_dict(first.config), planner,
                        first.config.scenario.n_svs) for planner in sweep.planners),
        modules=sweep.modules, import_paths=sweep.import_paths, user_metrics=sweep.metrics)
    expected = frozenset((p.index, pl, e) for p in points for pl in sweep.planners
                         for e in range(sweep.episodes))
    return StudyPlan(sweep=sweep, points=points, inputs=inputs, options=options,
                     expected=expected, out=out, previous=previous, setup=setup)


class IncompleteRun(OutputError):
    """The run ended without every expected row (infrastructure failures): ``--resume``
    computes the rest."""


class UserCodeError(OutputError):
    """A plugin broke the run (a planner's constructor raised, a module does not import in
    a worker, a metric returned a column that collides with a key or a built-in): the run
    stops, nothing is mixed."""


def _unguarded_main() -> bool:
    """The main module is a user's script (spawned workers import it first: without a
    ``__main__`` guard, each of them starts the run again and dies)."""
    import sys

    main = sys.modules.get("__main__")
    f = getattr(main, "__file__", None)
    return bool(f) and not str(f).endswith(("mcjax/cli.py", "bin/mcjax", "pytest"))


class _Collector:
    """Receives the task results of a run (step 3): rows and traces are buffered and written
    in parts; infrastructure failures are counted, never written as rows; results of a
    worker running other code are refused; a fatal result stops the run."""

    def __init__(self, plan: StudyPlan, done: set[TaskKey], meta: dict[str, str],
                 quiet: bool, flush_rows: int, flush_s: float):
        from tqdm import tqdm

        self.plan, self.out, self.meta = plan, plan.out, meta
        self.flush_rows, self.flush_s = flush_rows, flush_s
        self.quiet = quiet
        self.mine = worker_fingerprint()
        self.params_of = {p.index: p.params for p in plan.points}
        self.rows: list[dict] = []
        self.kinds: dict[str, dict | None] = {}  # user columns' kinds (None: not a user's)
        self.traces: list = []
        self.infra: list[str] = []
        self.wrote = False
        self.failures = 0
        self.last_flush = time.monotonic()
        self.remaining = {p.index: 0 for p in plan.points}
        for k in plan.expected - done:
            self.remaining[k[0]] += 1
        self.bar = tqdm(total=len(plan.expected), initial=len(done), disable=quiet, unit="ep",
                        dynamic_ncols=True, desc=plan.sweep.name)

    def _check_kinds(self, row: dict) -> None:
        """A user metric's column keeps one kind (number, boolean, string) over the run, as
        a parquet column must; workers check it among their own episodes, this across
        them."""
        from mcjax.metrics import column_clash, column_owner, value_kind

        for col, v in row.items():
            if col not in self.kinds:
                self.kinds[col] = None if column_clash(col) else {}
            seen = self.kinds[col]
            kind = value_kind(v) if seen is not None else None
            if kind is None:
                continue
            first = seen.setdefault("kind", kind)
            if first != kind:
                names = self.plan.sweep.metric_names
                who = column_owner(col, names)
                who = (f"metric {who!r}" if who else "a user metric (one of "
                       f"{', '.join(map(repr, names))})")
                raise UserCodeError(f"{who}: column {col[:80]!r} is a {kind} in one episode "
                                    f"but a {first} in another (one kind per column)")

    def flush(self) -> None:
        if self.rows or self.traces:
            self.out.write_rows(self.rows, self.meta, self.traces)
            self.wrote = True
        self.rows.clear()
        self.traces.clear()
        self.last_flush = time.monotonic()

    def __call__(self, res: TaskResult) -> None:
        from mcjax.stop import check_stop

        check_stop()
        where = f"{res.planner} episode {res.episode} (point {res.point})"
        if res.fatal is not None:
            raise UserCodeError(f"{res.fatal} ({where})")
        infra = res.infra
        if infra is None and res.worker != self.mine:
            infra = (f"a worker running other mcjax code or dependency versions (fingerprint "
                     f"{res.worker[:12] or 'none'}…, this process {self.mine[:12]}…)")
        self.bar.update(1)
        if infra is not None:
            self.infra.append(f"{where}: {infra}")
            return
        self._check_kinds(res.row)
        row = {**self.params_of[res.point], **res.row}
        self.rows.append(row)
        self.failures += bool(row.get("failed"))
        if res.trace is not None:
            tr = res.trace
            tr.insert(0, "episode", res.episode)
            tr.insert(0, "planner", res.planner)
            tr.insert(0, "point", res.point)
            self.traces.append(tr)
        self.bar.set_postfix(failures=self.failures, refresh=False)
        self.remaining[res.point] -= 1
        if self.remaining[res.point] == 0 and not self.quiet:
            params = ", ".join(f"{k}={v}" for k, v in self.params_of[res.point].items())
            self.bar.write(f"point {res.point}{f' ({params})' if params else ''}: done")
        if len(self.rows) >= self.flush_rows or time.monotonic() - self.last_flush > self.flush_s:
            self.flush()


def failed_run(e: BaseException, out: OutputDir, wrote: bool, manifest: dict,
               command: str) -> BaseException:
    """Record a run that stopped on ``e`` (an overwrite's staging folder or a fresh folder
    without rows is removed; otherwise the manifest says "interrupted") and return the error
    to raise: an OSError (a full disk, a vanished folder) becomes one line saying what to do.
    """
    err = e
    if isinstance(e, OSError):
        then = (f"the swap of the new output into it was interrupted; the next `mcjax "
                f"{command}` on it finishes the swap" if out.swapping else
                "the old output is left as it was" if out.work != out.root else
                f"rows written so far are kept; fix it and `mcjax {command} ... --resume` "
                "continues" if wrote else "nothing was kept")
        res = resource_named(e)  # a limit of the system: named (docs/design.md §4.4, rule 6)
        err = OutputError(f"--out {out.label}: {e.strerror or e} while writing "
                          f"({getattr(e, 'filename', None) or 'the output'})"
                          f"{': ' + res if res else ''}; {then}")
    try:
        if out.work != out.root or not wrote:  # an overwrite, or nothing written yet
            out.abort(wrote)
        elif not isinstance(e, IncompleteRun):  # its manifest says so already
            m = out.read_manifest() or manifest
            m.update({"status": "interrupted", "error": f"{type(e).__name__}: {e}"[:300],
                      "stopped": _now()})
            out.write_manifest(m)
    except (OSError, OutputError) as e2:  # e.g. the disk still full: the first error wins
        log.warning("--out %s: could not record the run's status (%s)", out.label, e2)
    return err


def run_manifest(sweep: Sweep, points, executor: str, workers: int, inputs: dict[str, str],
                 options: dict, previous: dict | None, resume: bool, *,
                 kind: str | None = None, **extra) -> dict:
    """The manifest of a starting run (``mcjax run``) or estimate (``kind = "estimate"``):
    what it computes (sweep, points with their configs, seed, input hashes, options), where
    (executor, workers, the workers' code fingerprint, provenance), and when (started,
    resumed; ``previous`` is the manifest a resume continues). ``extra`` keys follow
    ``status``."""
    return {
        "format": FORMAT,
        "kind": kind or "run",
        # the identity every part carries (docs/design.md §4.4); a resume keeps it
        "run_id": (previous or {}).get("run_id") or uuid.uuid4().hex,
        "sweep": sweep.to_dict(),
        "points": [{"point": p.index, "params": p.params,
                    "config_hash": config_hash(p.config), "config": to_dict(p.config)}
                   for p in points],
        "master_seed": sweep.seed, "executor": executor, "workers": workers,
        "inputs": inputs, "options": options,
        "worker_fingerprint": worker_fingerprint(),
        "started": (previous or {}).get("started", _now()),
        "resumed": [*((previous or {}).get("resumed") or [])] + ([_now()] if resume else []),
        "status": "running", **extra,
        **provenance(),
    }


def row_meta(manifest: dict) -> dict[str, str]:
    """The provenance every episode file carries (parquet key-value metadata): the manifest's
    sweep, seed, input hashes and versions, and the output's identity that every reader
    checks (the part's planner is added when it is written)."""
    return {"mcjax.provenance": json.dumps(
        {k: manifest[k] for k in ("sweep", "master_seed", "inputs", "mcjax", "git_commit",
                                  "python", "jax", "casadi", "numpy", "host")},
        default=str), IDENTITY: json.dumps(identity(manifest), sort_keys=True)}


def run_study(sweep: Sweep, out_dir: str | Path, *, executor: str = "process",
              workers: int | None = None, scheduler: str | None = None,
              dask_local: int | None = None, dask_batch: int = 4, resume: bool = False,
              overwrite: bool = False, traces: bool = False, fmt: str = "parquet",
              quiet: bool = False, flush_rows: int = 50, flush_s: float = 10.0,
              figures: dict[str, Callable] | None = None):
    """Run ``sweep`` into ``out_dir``; returns the final episode DataFrame. ``dask_batch``:
    episodes per Dask task. ``figures``: name -> ``draw(df, path)``, drawn into the output
    when the run completes and recorded in its manifest as mcjax's.

    The run is complete only when every expected (point, planner, episode) row is there and
    every row was computed by a worker running this process's code and dependency versions.
    A worker that died or ran other code is an infrastructure failure: its episodes get no
    row (never a planner failure), the run ends as ``incomplete`` with an
    :class:`IncompleteRun` error, and ``--resume`` computes them."""
    from mcjax.executors import make_executor

    figures = figures or {}
    plan = plan_study(sweep, out_dir, resume=resume, overwrite=overwrite, traces=traces,
                      fmt=fmt, figures=tuple(figures))
    out, old, total = plan.out, plan.previous, len(plan.expected)
    out.open()
    ex = None
    manifest: dict = {}
    col: _Collector | None = None
    try:
        done = out.done_keys(set(plan.expected), traces) if resume else set()
        ex = make_executor(executor, workers, scheduler, dask_local, plan.setup, dask_batch)
        manifest = run_manifest(sweep, plan.points, executor, ex.workers, plan.inputs,
                                plan.options, old, resume,
                                counts={"total": total, "done_before": len(done)})
        out.write_manifest(manifest)
        meta = row_meta(manifest)
        col = _Collector(plan, done, meta, quiet, flush_rows, flush_s)
        col.wrote = bool(done)
        t0 = time.perf_counter()
        try:
            ex.run(_tasks(sweep, plan.points, done, traces), col)
        finally:
            col.flush()
            col.bar.close()
        wall = time.perf_counter() - t0
        df = out.compact(meta, set(plan.expected))
        if fmt == "csv":
            out.write_csv(df)
        missing = plan.expected - (row_keys(df) if len(df) else set())
        counts = {"total": total, "done_before": len(done), "rows": int(len(df)),
                  "failed": int(df["failed"].sum()) if len(df) else 0,
                  "missing": len(missing)}
        if missing:
            manifest.update({"status": "incomplete", "stopped": _now(), "counts": counts,
                             "infrastructure_failures": col.infra[:200]})
            out.write_manifest(manifest)
            why = col.infra[0] if col.infra else "rows missing after the run"
            if (len(missing) == total and executor == "process" and _unguarded_main()
                    and all("died" in i for i in col.infra)):
                why += ("; in a script, call mcjax under `if __name__ == \"__main__\":` (the "
                        "process pool's workers start by importing the main module)")
            then = ("the old output is left as it was; run the --overwrite again"
                    if out.work != out.root else "nothing was kept; run it again"
                    if not col.wrote else "`mcjax run ... --resume` computes them")
            raise IncompleteRun(f"--out {out.label}: {len(missing)} of {total} episodes have "
                                f"no row ({why}{'; ...' if len(col.infra) > 1 else ''}); they "
                                f"are not counted as planner failures; {then}")
        for name, draw in figures.items():
            try:
                draw(df, out.work / name)
            except OSError as e:  # the plotting library's write names no file: this one
                e.filename = e.filename or str(out.work / name)
                raise
        manifest.update({"status": "complete", "finished": _now(), "wall_s": round(wall, 2),
                         "counts": counts})
        out.write_manifest(manifest)
        out.finish()
        return df
    except BaseException as e:
        if ex is not None:
            with contextlib.suppress(Exception):
                ex.close(kill=True)
            ex = None
        err = failed_run(e, out, col.wrote if col is not None else False, manifest, "run")
        if err is not e:
            raise err from None
        raise
    finally:
        if ex is not None:
            ex.close()
        out.close()
